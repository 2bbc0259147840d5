"""SCREncoder on the tiny pipeline: shapes, layer hooks + early exit, timestep, prompt, noise, input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scr_ft.encoder import PRESETS, SCREncoder, block_channels, preset_config
from scr_ft.encoder.preprocess import to_pixels


def _with_config(enc, **changes) -> SCREncoder:
    """The same loaded modules under another config (no reload)."""
    import dataclasses

    return SCREncoder(enc.unet, enc.vae, enc.text_encoder, enc.tokenizer, enc.scheduler,
                      dataclasses.replace(enc.config, **changes))


def test_default_output_is_paper_layers_concatenated_at_8x8(enc, images):
    assert enc.config.ordered_layers() == ("down_1", "down_2", "down_3", "mid")
    ch = block_channels(enc.unet.config)
    want = ch["down_1"] + ch["down_2"] + ch["down_3"] + ch["mid"]
    out = enc(images)
    assert out.shape == (2, want, 8, 8) and out.dtype == torch.float32
    assert enc.output_shape == (want, 8, 8) and torch.isfinite(out).all()
    # the concatenation is the raw maps, bilinearly resized, in U-Net order
    maps = enc.extract(images)
    assert [tuple(m.shape[-2:]) for m in maps.values()] == [(8, 8), (4, 4), (4, 4), (4, 4)]
    up = torch.nn.functional.interpolate(maps["mid"].float(), size=(8, 8), mode="bilinear", align_corners=False)
    assert torch.allclose(out[:, -ch["mid"]:], up)
    assert torch.equal(out[:, : ch["down_1"]], maps["down_1"].float())


def test_custom_layers_and_early_exit(enc, images):
    calls = {}
    hooks = [blk.register_forward_hook(lambda m, a, o, i=i: calls.__setitem__(i, calls.get(i, 0) + 1))
             for i, blk in enumerate(enc.unet.up_blocks)]
    try:
        enc(images)
        assert calls == {}, "up blocks ran although no up layer was selected"
        custom = _with_config(enc, layers=("down_0", "up_1"))
        out = custom(images)
        assert calls == {0: 1, 1: 1}, calls  # stopped right after up_1
    finally:
        for h in hooks:
            h.remove()
    ch = block_channels(enc.unet.config)
    assert out.shape == (2, ch["down_0"] + ch["up_1"], 8, 8)
    # early exit changes nothing: the same maps as a full forward
    z = enc.latents(images)
    text = enc._text(None, 2)
    full = enc._run_unet(z, text, ("down_0", "up_1"), early_exit=False)
    early = enc._run_unet(z, text, ("down_0", "up_1"), early_exit=True)
    assert all(torch.equal(full[k], early[k]) for k in full)


def test_timestep_noises_latents_and_reaches_the_unet(enc, images):
    seen = []
    h = enc.unet.register_forward_pre_hook(lambda m, args: seen.append(args[1].clone()))
    t200 = _with_config(enc, timestep=200)
    try:
        f0, f200 = enc(images), t200(images)
    finally:
        h.remove()
    assert seen[0].tolist() == [0, 0] and seen[1].tolist() == [200, 200]  # same t as the noise
    assert not torch.allclose(f0, f200, atol=1e-3)
    # t = 0: no noise at all, the latent is the scaled posterior mean
    pixels = to_pixels(images, 256)
    mean = enc.vae.encode(pixels).latent_dist.mean * enc.vae.config.scaling_factor
    assert torch.equal(enc.latents(images), mean)
    # t = 200: z_t = sqrt(a) z_0 + sqrt(1 - a) eps with the model's schedule
    a = enc.scheduler.alphas_cumprod[200]
    eps = (t200.latents(images) - a.sqrt() * mean) / (1 - a).sqrt()
    assert abs(eps.std().item() - 1) < 0.15


def test_prompt_changes_features(enc, images):
    prompted = _with_config(enc, prompt="Robot hand open the microwave")
    assert not torch.allclose(enc(images), prompted(images), atol=1e-4)
    assert torch.allclose(enc(images, prompt="Robot hand open the microwave"), prompted(images))
    per_image = enc(images, prompt=["", "Robot hand open the microwave"])
    assert torch.allclose(per_image[0], enc(images[:1])[0], atol=1e-5)


def test_noise_policies_and_posterior_sample(enc, images):
    fixed = _with_config(enc, timestep=200)
    # fixed noise: an image's features do not depend on the batch it is in
    assert torch.allclose(fixed(images)[1], fixed(images[1:])[0], atol=1e-5)
    rand = _with_config(enc, timestep=200, noise="random")
    assert not torch.allclose(rand(images), rand(images))
    sample = _with_config(enc, latent="sample")
    assert not torch.equal(sample.latents(images), enc.latents(images))


def test_input_forms_agree_and_crop_is_central():
    rgb = np.zeros((100, 200, 3), np.uint8)
    rgb[:, 50:150] = 200  # the central 100 x 100 square
    px = to_pixels(rgb, 64)
    assert px.shape == (1, 3, 64, 64) and px.min() >= -1 and px.max() <= 1
    assert torch.allclose(px, torch.full_like(px, 200 / 255 * 2 - 1), atol=1e-5)  # borders cropped away
    as_float = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255
    assert torch.allclose(to_pixels(as_float, 64), px, atol=1e-6)
    assert torch.equal(to_pixels(torch.from_numpy(rgb), 64), px)
    with pytest.raises(ValueError, match="uint8 input must be"):
        to_pixels(np.zeros((2, 3, 8, 8), np.uint8), 64)
    with pytest.raises(ValueError, match="float input must be"):
        to_pixels(np.zeros((2, 8, 8, 3), np.float32), 64)


def test_presets_follow_the_paper_table(tiny_model):
    assert preset_config("metaworld").timestep == 200 and preset_config("metaworld").compression_dim == 3072
    ovmm = preset_config("ovmm")
    assert ovmm.timestep == 100 and ovmm.attention
    assert preset_config("franka_kitchen").timestep == 0
    assert {preset_config(p).compression_dim for p in ("referring_expressions", "grasp_prediction")} == {8192}
    assert all(preset_config(p).layers == ("down_1", "down_2", "down_3", "mid") for p in PRESETS)
    enc = SCREncoder.from_pretrained(tiny_model, preset="metaworld", prompt="x", device="cpu")
    assert enc.config.timestep == 200 and enc.config.prompt == "x"  # overrides beat the preset
    # a bare U-Net folder (e.g. a published unet_ema) on top of a base pipeline
    bare = SCREncoder.from_pretrained(tiny_model, unet=tiny_model / "unet", device="cpu")
    assert bare.config.timestep == 0 and bare.out_channels == enc.out_channels
    with pytest.raises(ValueError, match="preset 'kitchen' unknown"):
        SCREncoder.from_pretrained(tiny_model, preset="kitchen")
    with pytest.raises(ValueError, match="layers: .*down_9"):
        SCREncoder.from_pretrained(tiny_model, layers=("down_9",))
    with pytest.raises(ValueError, match="unknown key"):
        SCREncoder.from_pretrained(tiny_model, timesteps=3)


def test_compression_layer(enc, images):
    layer = enc.compression_layer()
    conv, norm, relu, flat = layer
    assert isinstance(conv, torch.nn.Conv2d) and conv.kernel_size == (3, 3) and conv.bias is None
    assert conv.in_channels == enc.out_channels and conv.out_channels == 32  # 2048 / (8 x 8)
    assert isinstance(norm, torch.nn.GroupNorm) and norm.num_groups == 1
    assert isinstance(relu, torch.nn.ReLU) and isinstance(flat, torch.nn.Flatten)
    torch.nn.ModuleDict({"enc": enc, "head": layer}).train()
    assert layer.training and not enc.training and not enc.unet.training  # the representation stays frozen
    assert not any(p.requires_grad for p in enc.parameters())
    assert layer(enc(images)).shape == (2, 2048)
    assert enc.compression_layer(3072)(enc(images)).shape == (2, 3072)
    with pytest.raises(ValueError, match="multiple of spatial_size"):
        enc.compression_layer(3000)


def test_attention_maps(enc, images):
    prompt = "Robot hand open the microwave"
    maps = enc.attention_maps(images, prompt)
    assert maps.words == ["robot", "hand", "open", "the", "microwave"]
    assert maps.maps.shape == (2, 5, 32, 32) and maps.tokens.shape == (2, 77, 32, 32)
    assert (maps.maps >= 0).all() and torch.equal(maps.maps[:, 4], maps.tokens[:, 5])
    assert maps.resized(8).shape == (2, 5, 8, 8)
    # recording leaves the U-Net's computation and processors as they were
    before = dict(enc.unet.attn_processors)
    feats, maps2 = enc(images, prompt=prompt, return_attention=True)
    assert torch.allclose(feats, enc(images, prompt=prompt), atol=1e-5)
    assert torch.allclose(maps2.maps, maps.maps)
    assert {k: type(v) for k, v in enc.unet.attn_processors.items()} == {k: type(v) for k, v in before.items()}
    with pytest.raises(ValueError, match="non-empty prompt"):
        enc.attention_maps(images, "")


def test_word_spans_merge_subword_pieces(enc):
    from scr_ft.encoder.attention import word_spans

    words, spans = word_spans(enc.tokenizer, "microwaveoven door")
    pieces = enc.tokenizer.tokenize("microwaveoven door")
    assert words[-1] == "door" and len(words) == 2
    assert sum(len(s) for s in spans) == len(pieces) and spans[0][0] == 1  # position 0 is BOS
