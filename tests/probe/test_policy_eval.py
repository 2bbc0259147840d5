"""`scr-ft probe --policy`'s evaluation loop (probe/policy_eval.py) with actors that need no LeRobot:
the scripted expert succeeds on the probe's evaluation episodes, a motionless arm does not, and the
outputs are the probe's (results.json, the table). The LeRobot half: tests/policy/test_lerobot_policy.py."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scr_ft.probe import ProbeConfig
from scr_ft.probe.envs.demos import EVAL_SEED_BASE
from scr_ft.probe.envs.pool import EnvPool
from scr_ft.probe.policy_eval import _rollouts, evaluate_actor


class Still:
    """Zero actions: the arm never reaches the switch."""

    camera = "left"

    def __init__(self):
        self.resets, self.batches = 0, []

    def reset(self):
        self.resets += 1

    def act(self, images, proprio, task):
        self.batches.append((images.shape, proprio.shape, task))
        return np.zeros((len(images), 9), np.float32)


class Expert(Still):
    """The scripted expert of each env of a local pool, made fresh at every wave."""

    def __init__(self, pool):
        super().__init__()
        self.pool, self.experts = pool, []

    def reset(self):
        super().reset()
        self.experts = None  # made on the first act of the wave, after the envs' reset

    def act(self, images, proprio, task):
        from scr_ft.probe.envs.kitchen_expert import ScriptedExpert

        super().act(images, proprio, task)
        if self.experts is None:
            self.experts = [ScriptedExpert(env) for env in self.pool._local.envs[:len(images)]]
        return np.stack([e.act() for e in self.experts]).astype(np.float32)


def test_expert_succeeds_and_a_still_arm_fails_on_the_probe_episodes():
    seeds = [EVAL_SEED_BASE + k for k in range(3)]
    with EnvPool("franka-kitchen", "light_on", 2, 64, 120) as pool:
        expert = Expert(pool)
        assert _rollouts(expert, pool, "light_on", seeds, stop_at_success=True) == [True, True, True]
        assert expert.resets == 2  # waves of 2 + 1 episodes
        # every step sees the whole wave (ended episodes keep their last frame): batches of 2, then 1
        assert {b[0] for b in expert.batches} == {(2, 64, 64, 3), (1, 64, 64, 3)}
        assert all(b[1][1] == 24 and b[2] == "light_on" for b in expert.batches)
    with EnvPool("franka-kitchen", "light_on", 2, 64, 10) as pool:
        still = Still()
        assert _rollouts(still, pool, "light_on", seeds[:2], stop_at_success=True) == [False, False]
        assert len(still.batches) == 10  # to the horizon


def test_evaluate_actor_writes_the_probe_outputs(tmp_path):
    cfg = ProbeConfig.quick(out=str(tmp_path / "out"), eval_episodes=2, horizon=5, image_size=64, parallel_envs=2,
                            env_workers=0)
    result = evaluate_actor(Still(), cfg, "still", {"kind": "test", "path": "nowhere"}, progress=False)
    doc = json.loads((tmp_path / "out" / "results.json").read_text())
    assert doc["summary"]["still"]["mean"] == 0.0 and [r["task"] for r in doc["runs"]] == ["light_on"]
    assert doc["config"]["policy"] == "nowhere" and doc["config"]["eval_episodes"] == 2
    md = (tmp_path / "out" / "results.md").read_text()
    assert "| still | 0.0 ± 0.0 | **0.0 ± 0.0** |" in md and "trained policy nowhere" in md
    assert result.rows[0].camera == "left"


def test_a_policy_camera_the_suite_lacks_is_an_error_naming_it(tmp_path):
    class Front(Still):
        camera = "front"  # e.g. a policy trained on a LeRobot dataset of another robot's cameras

    cfg = ProbeConfig.quick(out=str(tmp_path / "out"), eval_episodes=1, horizon=1, image_size=64, env_workers=0)
    with pytest.raises(ValueError, match=r"policy camera 'front' is not a franka-kitchen camera; the suite has .*left"):
        evaluate_actor(Front(), cfg, "front", {}, progress=False)
    assert not (tmp_path / "out").exists()  # refused before any env was made or output written
