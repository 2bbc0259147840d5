"""Closed-loop evaluation of an already trained policy (a LeRobot checkpoint) in the probe's suites.

`scr-ft probe --policy CHECKPOINT`: the probe's evaluation without its BC training. The same
envs, evaluation seeds (`EVAL_SEED_BASE + k`, k < eval_episodes), horizon, kitchen shift and
success rule as `scr-ft probe`, and its outputs (results.json/.csv/.md/.png, the same table), so
a LeRobot-trained policy and the probe's BC on the same encoder sit side by side
(`scr-ft compare probe/results.json policy/results.json`). The policy is one trained model, so it
is one row per task (seed 0), scored by its single evaluation.

An actor is anything with `camera` (the suite camera it watches), `reset()` (called before each
wave of episodes) and `act(images uint8 [B, H, W, 3], proprio [B, P], task) -> actions [B, A]`.
Episodes run in lockstep waves of `parallel_envs`; an episode that has ended keeps its last
observation in the batch until the wave ends, so a policy that queues action chunks sees one
fixed batch per wave (its actions for ended episodes are dropped).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from .config import ProbeConfig
from .envs.demos import EVAL_SEED_BASE
from .envs.pool import EnvPool
from .report import ProbeResult, RunRow, write_outputs

log = logging.getLogger(__name__)


def evaluate_actor(actor, cfg: ProbeConfig, label: str, identity: dict[str, Any], progress: bool = True) -> ProbeResult:
    """Success rate of `actor` on every task of `cfg` over the probe's evaluation episodes; writes
    the probe's outputs under cfg.out."""
    from .envs.suites import get_suite

    cfg = cfg.resolve()
    suite = get_suite(cfg.suite)
    if actor.camera not in suite.cameras:
        raise ValueError(f"policy camera {actor.camera!r} is not a {cfg.suite} camera; the suite has "
                         f"{', '.join(suite.cameras)}")
    stop_at_success = not suite.success_at_end
    seeds = [EVAL_SEED_BASE + k for k in range(cfg.eval_episodes)]
    seconds = {"envs": 0.0, "eval": 0.0, "report": 0.0}
    rows = []
    for task in cfg.tasks:
        t0 = time.perf_counter()
        options = {"scene_shift": cfg.scene_shift} if cfg.scene_shift else {}
        pool = EnvPool(cfg.suite, task, min(cfg.parallel_envs, len(seeds)), cfg.image_size, cfg.horizon,
                       cfg.env_workers, options)
        seconds["envs"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        try:
            successes = _rollouts(actor, pool, task, seeds, stop_at_success)
        finally:
            pool.close()
        seconds["eval"] += time.perf_counter() - t0
        rate = float(np.mean(successes))
        rows.append(RunRow(label, task, actor.camera, 0, rate, 0, [{"epoch": 0, "loss": None, "success": rate}]))
        if progress:
            print(f"  {label} {task} {actor.camera}: success {rate:.2f} ({sum(successes)}/{len(successes)})", flush=True)
    config = {**cfg.to_dict(), "cameras": [actor.camera], "seeds": [0], "epochs": 0, "eval_every": 0,
              "policy": identity.get("path", label)}
    result = ProbeResult(config=config, encoders=[{"name": label, **identity}], rows=rows,
                         expert={}, seconds=seconds, out=str(cfg.out))
    write_outputs(result, Path(cfg.out))
    return result


def _rollouts(actor, pool: EnvPool, task: str, seeds: list[int], stop_at_success: bool) -> list[bool]:
    """One success flag per seed: waves of len(pool) episodes, stepped together."""
    out = []
    cam = actor.camera
    for start in range(0, len(seeds), len(pool)):
        wave = seeds[start:start + len(pool)]
        actor.reset()
        obs = pool.reset([(i, s, cam, False) for i, s in enumerate(wave)])
        last = [o.image for o in obs]  # an ended episode renders no frame: its last one stays in the batch
        alive = list(range(len(wave)))
        while alive:
            actions = np.asarray(actor.act(np.stack(last), np.stack([o.proprio for o in obs]), task), np.float32)
            stepped = pool.step([(i, actions[i], cam, False) for i in alive], stop_at_success)
            still = []
            for i, o in zip(alive, stepped, strict=True):
                obs[i] = o
                if o.image is not None:
                    last[i] = o.image
                if not ((o.success and stop_at_success) or o.done):
                    still.append(i)
            alive = still
        out += [o.success for o in obs]
    return out


class LeRobotActor:
    """A LeRobot policy checkpoint (`.../checkpoints/last/pretrained_model`, or a hub id) as an actor,
    loaded as `lerobot-eval` loads one: the policy class of its `type` (plugins included, e.g.
    `lerobot_policy_scr`), its saved pre/post processors (normalisation with the training stats).

    Observations: `observation.images.<camera>` = the frame as float [0, 1] CHW, `observation.state`
    = the suite's proprioception, `task` = the task name; actions are clipped to [-1, 1], as the
    probe's BC policies' are.
    """

    def __init__(self, path: str, device: str = "cpu"):
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors
        from lerobot.utils.import_utils import register_third_party_plugins

        register_third_party_plugins()
        self.path, self.torch = str(path), torch
        cfg = PreTrainedConfig.from_pretrained(self.path)
        cfg.device = device
        self.policy = get_policy_class(cfg.type).from_pretrained(self.path, config=cfg)
        self.pre, self.post = make_pre_post_processors(
            cfg, pretrained_path=self.path, preprocessor_overrides={"device_processor": {"device": device}})
        images = list(cfg.image_features)
        if len(images) != 1:
            raise ValueError(f"{path}: the closed-loop probe renders one camera per episode; this policy takes "
                             f"{len(images) or 'no'} ({', '.join(images)})")
        self.image_key = images[0]
        self.camera = self.image_key.removeprefix("observation.images.")
        self.shape = tuple(cfg.image_features[self.image_key].shape)
        state = cfg.robot_state_feature
        self.state_dim = state.shape[0] if state is not None else None
        self.type = cfg.type

    def identity(self) -> dict[str, Any]:
        return {"kind": f"lerobot:{self.type}", "path": str(Path(self.path).resolve()) if Path(self.path).exists()
                else self.path, "camera": self.image_key, **_scr_fields(self.policy.config)}

    def reset(self) -> None:
        self.policy.reset()

    def act(self, images: np.ndarray, proprio: np.ndarray, task: str) -> np.ndarray:
        torch = self.torch
        if images.shape[1:] != (self.shape[1], self.shape[2], 3):
            raise ValueError(f"{self.path}: camera {self.image_key} was trained on {self.shape[1]}x{self.shape[2]} "
                             f"frames, the probe renders {images.shape[1]}x{images.shape[2]}: pass "
                             f"image_size={self.shape[1]}")
        if self.state_dim is not None and proprio.shape[1] != self.state_dim:
            raise ValueError(f"{self.path}: observation.state has {self.state_dim} values, the suite's "
                             f"proprioception {proprio.shape[1]}")
        batch = {self.image_key: torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0),
                 "task": [task] * len(images)}
        if self.state_dim is not None:
            batch["observation.state"] = torch.from_numpy(np.ascontiguousarray(proprio, np.float32))
        with torch.no_grad():
            action = self.post(self.policy.select_action(self.pre(batch)))
        return action.float().clamp(-1, 1).cpu().numpy()


def _scr_fields(config) -> dict[str, Any]:
    """The export a `scr` policy reads (its encoder, preset and fingerprint), for results.json."""
    return {k: getattr(config, k) for k in ("encoder", "preset", "encoder_fingerprint") if hasattr(config, k)}
