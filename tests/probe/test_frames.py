"""What the evaluation renders is unchanged: the frames of a fixed rollout hash to 62858b0's, in this
process and in render workers (whose Mesa rasterizer threads scr-ft now sets); and the encoders that
read no image (state, blind) render nothing."""

from __future__ import annotations

import pytest
import torch

from scr_ft.probe.bc import BCPolicy, rollout_many
from scr_ft.probe.envs.pool import EnvPool
from scr_ft.probe.features import EncoderSpec, FeatureEncoder
from tests.conftest import load_script

# `python bench/frame_hashes.py --repo <checkout of 62858b0>` printed these (mujoco 3.3.0, Mesa 22.3.6
# llvmpipe); the same command on this tree must print them too
REFERENCE_62858B0 = {"frames": "af40458ffd1edf74e180f167722f902c6b5aaca742d0754c6e2cad5421c082b9",
                     "proprio": "61c5df27fa93f3673d42e600fbe125567f61720461dd5a4e7d0a0c819b2953bb"}


def _bench():
    return load_script("bench/frame_hashes.py")


@pytest.mark.parametrize("workers", [0, 2])
def test_frames_equal_the_reference_commit_pixel_for_pixel(workers):
    assert _bench().rollout_hash(workers) == REFERENCE_62858B0


@pytest.mark.parametrize("kind", ["state", "blind"])
def test_encoders_without_an_image_render_nothing(kind, monkeypatch):
    from scr_ft.probe.envs.kitchen import KitchenEnv

    def no_render(self, camera):
        raise AssertionError(f"{kind} rendered {camera}")

    monkeypatch.setattr(KitchenEnv, "render", no_render)
    enc = FeatureEncoder(EncoderSpec(kind))
    with EnvPool("franka-kitchen", "knob_on", 2, 32, 4, workers=0) as pool:
        dim = len(pool._local.envs[0].task_state()) if kind == "state" else 0
        policy = BCPolicy((dim,), 0)
        policy.p_mean, policy.p_std = torch.zeros(24), torch.ones(24)
        policy.a_mean, policy.a_std = torch.zeros(9), torch.ones(9)
        (rate, video), = rollout_many([(policy.eval(), None)], enc, pool, [1_000_000, 1_000_001], video_episodes=[1])
    assert video == [] and 0.0 <= rate <= 1.0
