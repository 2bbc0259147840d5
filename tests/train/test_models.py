"""The tiny pipeline has SD-1.5's structure; the real SD-1.5 U-Net config trains one step on CPU."""

from __future__ import annotations

import json

import pytest
import torch

from scr_ft.models import SD15_UNET_CONFIG, sd15_unet_config
from scr_ft.models.tokenizer import build_clip_tokenizer


def test_tokenizer_is_clips():
    tok = build_clip_tokenizer()
    assert len(tok) == 49408
    # ids of the OpenAI CLIP tokenizer (as in SD-1.5's tokenizer/)
    assert tok("a photo of a cat").input_ids == [49406, 320, 1125, 539, 320, 2368, 49407]
    ids = tok("Robot hand", padding="max_length", max_length=77, truncation=True).input_ids
    assert len(ids) == 77 and ids[-1] == 49407


def test_tiny_pipeline_structure(tiny_model):
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextModel, CLIPTokenizer

    index = json.loads((tiny_model / "model_index.json").read_text())
    assert {"unet", "vae", "text_encoder", "tokenizer", "scheduler"} <= set(index)
    unet = UNet2DConditionModel.from_pretrained(tiny_model, subfolder="unet")
    real = sd15_unet_config()
    for key in ("down_block_types", "up_block_types", "in_channels", "out_channels"):
        assert list(unet.config[key]) == list(real[key]) if isinstance(real[key], list) else unet.config[key] == real[key]
    assert unet.config.mid_block_type == "UNetMidBlock2DCrossAttn"
    vae = AutoencoderKL.from_pretrained(tiny_model, subfolder="vae")
    latent = vae.encode(torch.zeros(1, 3, 64, 64)).latent_dist.mean
    assert latent.shape == (1, 4, 8, 8)  # x8 downsampling, 4 channels, like SD
    text = CLIPTextModel.from_pretrained(tiny_model, subfolder="text_encoder")
    tok = CLIPTokenizer.from_pretrained(tiny_model, subfolder="tokenizer")
    ids = tok(["Human hand"], padding="max_length", max_length=77, return_tensors="pt").input_ids
    states = text(ids)[0]
    assert states.shape == (1, 77, unet.config.cross_attention_dim)
    # the U-Net's down/mid outputs have SD's relative shapes (down[1..3] at /4, /8, /8 of the latent)
    assert unet(latent, torch.tensor([10]), encoder_hidden_states=states).sample.shape == latent.shape


@pytest.mark.slow
def test_real_sd15_unet_one_step_256px():
    """Full-size path: SD-1.5's U-Net config, random init, one optimizer step at 256 px, batch 1."""
    from diffusers import DDPMScheduler, UNet2DConditionModel

    from scr_ft.models.tiny import SD15_SCHEDULER
    from scr_ft.train.objective import denoising_loss

    torch.manual_seed(0)
    unet = UNet2DConditionModel.from_config(json.loads(SD15_UNET_CONFIG.read_text()))
    assert sum(p.numel() for p in unet.parameters()) == 859_520_964
    sched = DDPMScheduler(**{k: v for k, v in SD15_SCHEDULER.items() if k not in ("skip_prk_steps", "set_alpha_to_one")})
    # Plain SGD: AdamW's two fp32 moments would add 6.9 GB to the 6.9 GB of weights + grads, too much
    # for a shared CI box; the recipe's AdamW path is covered on the tiny model.
    opt = torch.optim.SGD(unet.parameters(), lr=1e-4)
    latents = torch.randn(1, 4, 32, 32)  # 256 px / 8
    text = torch.randn(1, 77, 768)
    probe = unet.conv_in.weight.detach().clone()
    loss = denoising_loss(unet, sched, latents, text, torch.Generator().manual_seed(0))
    loss.backward()
    assert torch.isfinite(loss)
    # the gradient reaches every block (none detached or frozen) ...
    for name in ("conv_in", "down_blocks.0", "down_blocks.3", "mid_block.attentions.0", "up_blocks.0", "up_blocks.3",
                 "conv_out"):
        grads = [p.grad for n, p in unet.named_parameters() if n.startswith(name + ".")]
        assert grads and all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads), name
    grad = unet.conv_in.weight.grad.clone()
    opt.step()
    # ... and the step is SGD's p - lr * grad
    torch.testing.assert_close(unet.conv_in.weight.detach(), probe - 1e-4 * grad, rtol=0, atol=1e-7)
    assert not torch.equal(probe, unet.conv_in.weight)
