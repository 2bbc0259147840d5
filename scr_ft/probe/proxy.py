"""The offline probe proxy: `offline_action_error(...)` needs no simulator at all: features of a few
demo episodes from a checkpoint's U-Net, a short BC fit, and the action-prediction error on
held-out episodes (lower is better). `scr-ft train --probe-every N` runs it on checkpoints
(scr_ft/commands/train.py wires it into the trainer).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .config import ProbeConfig
from .envs.suites import DEFAULT_SUITE
from .features import EncoderSpec, FeatureEncoder, TaskFeatures, demo_features


def ensure_proxy_demos(demos: str | Path, per_task: int = 5, image_size: int = 128,
                       cameras: tuple[str, ...] | None = None, suite: str = DEFAULT_SUITE) -> Path:
    """The small demo set `offline_action_error` reads, written once (needs the suite's simulator then).
    Cameras default to the suite's first default camera (kitchen: left)."""
    from .envs.demos import DemoConfig, read_summary, write_demos
    from .envs.suites import get_suite

    cameras = tuple(cameras) if cameras is not None else get_suite(suite).default_cameras[:1]
    doc = read_summary(demos, missing_ok=True)
    if doc is None or any(t.get("episodes", 0) < per_task for t in doc["tasks"].values()):
        write_demos(demos, DemoConfig(suite=suite, cameras=cameras, per_task=per_task, image_size=image_size),
                    progress=False)
    return Path(demos)


def _split(data: TaskFeatures, held_out: int) -> tuple[TaskFeatures, TaskFeatures]:
    n_train = sum(data.lengths[: len(data.lengths) - held_out])

    def part(sl, lengths):
        return TaskFeatures(data.features[sl], data.proprio[sl], data.action[sl], lengths)

    k = len(data.lengths) - held_out
    return part(slice(0, n_train), data.lengths[:k]), part(slice(n_train, None), data.lengths[k:])


def offline_action_error(model: str | Path, demos: str | Path, *, unet: str | Path | None = None,
                         tasks: tuple[str, ...] | None = None, camera: str | None = None, episodes: int = 5,
                         held_out: int = 1, epochs: int = 50, lr: float = 1e-3, seed: int = 0,
                         device: str | None = None, encoder: FeatureEncoder | None = None,
                         encoder_overrides: dict | None = None, head_norm: str = "group") -> dict:
    """Held-out action MSE (in normalised action units) of BC on frozen features.

    Args:
        model: a diffusers SD folder (the training run's base pipeline, or an export).
        demos: a demos folder (`scr-ft probe-demos --out DEMOS --demos-per-task 5 --image-size 128`).
        unet: the checkpoint's U-Net folder, replacing `model`'s unet/ (e.g. `<ckpt>/unet_ema`).
        tasks / camera: default every task of the demos and their first camera.
        episodes: demo episodes used per task, of which the last `held_out` are held out.
        encoder: an already built FeatureEncoder (then model/unet are not loaded).
        encoder_overrides: EncoderConfig fields, e.g. {"resolution": 128} for a cheaper proxy.
        head_norm: the BC head's normalisation, `group` or `batch` (ProbeConfig.head_norm).

    Returns:
        {"action_mse": mean over tasks, "per_task": {task: mse}, "frames_encoded", "seconds"}.
    """
    import torch

    from .bc import history_index, train_bc
    from .envs.demos import DemoSet
    from .envs.suites import get_suite

    t0 = time.perf_counter()
    ds = DemoSet(demos)
    suite = get_suite(ds.suite)
    protocol = ProbeConfig.for_suite(ds.suite)  # the suite's MLP and history window
    tasks = tuple(tasks or ds.tasks)
    camera = camera or ds.cameras[0]
    if episodes <= held_out:
        raise ValueError(f"episodes ({episodes}) must exceed held_out ({held_out})")
    enc = encoder or FeatureEncoder(EncoderSpec(kind="scr", path=str(model), unet=str(unet) if unet else None,
                                                preset=suite.preset, overrides=dict(encoder_overrides or {})),
                                    device=device)
    per_task, frames = {}, 0
    for task in tasks:
        data = demo_features(enc, ds, task, camera, cache_dir=None, limit=episodes)
        frames += data.computed
        if len(data.lengths) <= held_out:
            raise ValueError(f"{demos}: task {task} has {len(data.lengths)} episodes, need > {held_out}")
        train, test = _split(data, held_out)
        res = train_bc(train, epochs, 128, lr, 256, enc.compression_dim or 2048, seed, device=device or "cpu",
                       hidden_layers=protocol.hidden_layers, activation=protocol.activation, history=protocol.history,
                       head_norm=head_norm)
        policy = res.policy.eval()
        with torch.no_grad():
            dev = policy.p_mean.device
            window = history_index(test.lengths, protocol.history).to(dev)
            pred = policy(test.features.to(dev)[window], torch.from_numpy(test.proprio).to(dev))
            target = (torch.from_numpy(test.action).to(dev) - policy.a_mean) / policy.a_std
            per_task[task] = float(torch.mean((pred - target) ** 2))
    return {"action_mse": float(np.mean(list(per_task.values()))), "per_task": per_task, "frames_encoded": frames,
            "camera": camera, "seconds": round(time.perf_counter() - t0, 2)}
