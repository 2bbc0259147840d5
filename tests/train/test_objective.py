"""The loss target follows prediction_type; generators are per rank and reproducible; LR shapes."""

from __future__ import annotations

import pytest
import torch
from diffusers import DDPMScheduler

from scr_ft.train.config import TrainConfig
from scr_ft.train.objective import denoising_loss, lr_lambda, step_generator


class Echo(torch.nn.Module):
    """A 'U-Net' that returns its input, so the loss exposes the target it was compared with."""

    def forward(self, x, t, encoder_hidden_states):
        return type("Out", (), {"sample": x})()


@pytest.mark.parametrize("kind", ["epsilon", "v_prediction", "sample"])
def test_target_follows_prediction_type(kind):
    sched = DDPMScheduler(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012, prediction_type=kind)
    x0 = torch.randn(4, 4, 8, 8)
    loss = denoising_loss(Echo(), sched, x0, None, torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(x0.shape, generator=g)
    t = torch.randint(0, 1000, (4,), generator=g)
    noisy = sched.add_noise(x0, noise, t)
    target = {"epsilon": noise, "v_prediction": sched.get_velocity(x0, noise, t), "sample": x0}[kind]
    assert loss.item() == pytest.approx(torch.mean((noisy - target) ** 2).item(), rel=1e-5)
    weighted = denoising_loss(Echo(), sched, x0, None, torch.Generator().manual_seed(0), snr_gamma=0.01)
    assert weighted.item() != pytest.approx(loss.item())


def test_generators_distinct_per_rank_and_reproducible():
    draw = lambda *k: torch.randn(8, generator=step_generator(*k, torch.device("cpu")))
    assert torch.equal(draw(0, 1, 5, 0), draw(0, 1, 5, 0))
    assert not torch.equal(draw(0, 0, 5, 0), draw(0, 1, 5, 0))  # rank
    assert not torch.equal(draw(0, 0, 5, 0), draw(0, 0, 6, 0))  # step
    assert not torch.equal(draw(0, 0, 5, 0), draw(0, 0, 5, 1))  # micro-batch


def test_lr_shapes():
    f = lr_lambda(TrainConfig(max_steps=10, lr_warmup_steps=2, lr_scheduler="linear"))
    assert [round(f(s), 3) for s in (0, 1, 2, 6, 10)] == [0.5, 1.0, 1.0, 0.5, 0.0]
    c = lr_lambda(TrainConfig(max_steps=10, lr_scheduler="cosine"))
    assert c(0) == 1.0 and c(5) == pytest.approx(0.5) and c(10) == pytest.approx(0.0)
    assert lr_lambda(TrainConfig())(4999) == 1.0
