"""The loss target follows prediction_type; generators are per rank and reproducible; LR shapes."""

from __future__ import annotations

import math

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


class Record(torch.nn.Module):
    """A 'U-Net' that predicts zeros and keeps what it was given: x_t and t (the loss is then E[w * target^2])."""

    def forward(self, x, t, encoder_hidden_states):
        self.x, self.t = x, t
        return type("Out", (), {"sample": torch.zeros_like(x)})()


def _scheduler(kind="epsilon") -> DDPMScheduler:
    return DDPMScheduler(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012, prediction_type=kind)


@pytest.mark.parametrize("kind", ["epsilon", "v_prediction", "sample"])
def test_min_snr_weight_is_the_hand_computed_one(kind):
    """min-SNR-gamma (Hang et al. 2023): w = min(SNR, gamma) / SNR for epsilon, / (SNR + 1) for v, raw for x0."""
    sched, gamma = _scheduler(kind), 5.0
    x0 = torch.randn(16, 4, 8, 8, generator=torch.Generator().manual_seed(1))
    unet = Record()
    loss = denoising_loss(unet, sched, x0, None, torch.Generator().manual_seed(0), snr_gamma=gamma)
    ac = sched.alphas_cumprod[unet.t].view(-1, 1, 1, 1)
    noise = (unet.x - ac.sqrt() * x0) / (1 - ac).sqrt()  # x_t = sqrt(ac) x0 + sqrt(1 - ac) noise
    target = {"epsilon": noise, "v_prediction": ac.sqrt() * noise - (1 - ac).sqrt() * x0, "sample": x0}[kind]
    per_image = target.pow(2).mean(dim=(1, 2, 3))
    snr = (ac / (1 - ac)).flatten()
    assert (snr > gamma).any() and (snr < gamma).any()  # both sides of the clip are in the batch
    clipped = torch.minimum(snr, torch.tensor(gamma))
    weight = {"epsilon": clipped / snr, "v_prediction": clipped / (snr + 1), "sample": clipped}[kind]
    assert loss.item() == pytest.approx((weight * per_image).mean().item(), rel=1e-4)
    plain = denoising_loss(Record(), sched, x0, None, torch.Generator().manual_seed(0))
    assert plain.item() == pytest.approx(per_image.mean().item(), rel=1e-4)
    if kind == "epsilon":  # images with SNR <= gamma keep weight 1; only the low-noise ones are scaled down
        assert torch.equal(weight[snr <= gamma], torch.ones(int((snr <= gamma).sum())))
        assert (weight[snr > gamma] < 1).all()


def test_noise_offset_shifts_each_channel_by_offset_times_a_normal():
    """noise + offset * N(0, 1) per (image, channel) (Guttenberg's offset noise), constant over the pixels."""
    sched, offset = _scheduler(), 0.1
    x0 = torch.zeros(16, 4, 32, 32)  # then x_t = sqrt(1 - ac) * noise: the noise is read back exactly

    def drawn_noise(noise_offset: float) -> torch.Tensor:
        unet = Record()
        denoising_loss(unet, sched, x0, None, torch.Generator().manual_seed(0), noise_offset=noise_offset)
        return unet.x / (1 - sched.alphas_cumprod[unet.t]).sqrt().view(-1, 1, 1, 1)

    plain, shifted = drawn_noise(0.0), drawn_noise(offset)
    shift = shifted - plain  # the same pixel noise: the first draw of the same generator
    per_channel = shift.mean(dim=(2, 3), keepdim=True)
    torch.testing.assert_close(shift, per_channel.expand_as(shift), atol=1e-5, rtol=0)  # one value per channel
    assert per_channel.std().item() == pytest.approx(offset, rel=0.25)  # 64 draws of offset * N(0, 1)
    assert per_channel.abs().mean().item() == pytest.approx(offset * (2 / math.pi) ** 0.5, rel=0.25)
    # a channel's mean: 1024 unit normals alone (sd 1/32), with the shift (sd sqrt(offset^2 + 1/1024))
    assert plain.mean(dim=(2, 3)).std().item() == pytest.approx(1 / 32, rel=0.25)
    assert shifted.mean(dim=(2, 3)).std().item() == pytest.approx((offset**2 + 1 / 1024) ** 0.5, rel=0.25)
    assert plain.std().item() == pytest.approx(1.0, rel=0.02)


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
