"""SCREncoder on the real SD-1.5 configs (U-Net, VAE, CLIP ViT-L/14 text tower; random weights).

One 256 px image: the paper's shapes must come out of the stock diffusers blocks.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scr_ft.encoder import EncoderConfig, SCREncoder


@pytest.mark.slow
def test_sd15_shapes_at_256px():
    from diffusers import DDPMScheduler

    from scr_ft.models import build_tiny_pipeline

    torch.manual_seed(0)
    pipe = build_tiny_pipeline(None, full_size=True)  # SD-1.5 sizes, nothing written to disk
    assert sum(p.numel() for p in pipe.unet.parameters()) == 859_520_964
    enc = SCREncoder(pipe.unet, pipe.vae, pipe.text_encoder, pipe.tokenizer,
                     DDPMScheduler.from_config(pipe.scheduler.config), EncoderConfig())
    ran_up = []
    h = pipe.unet.up_blocks[0].register_forward_hook(lambda *a: ran_up.append(1))
    blocks = {"down_1": pipe.unet.down_blocks[1], "down_2": pipe.unet.down_blocks[2],
              "down_3": pipe.unet.down_blocks[3], "mid": pipe.unet.mid_block}
    maps = {}
    hooks = [b.register_forward_hook(lambda m, a, o, n=n: maps.__setitem__(n, o[0] if isinstance(o, tuple) else o))
             for n, b in blocks.items()]
    frame = np.random.default_rng(0).integers(0, 256, (1, 240, 320, 3), dtype=np.uint8)
    try:
        out = enc(frame)
    finally:
        for x in [h, *hooks]:
            x.remove()
    seen = {n: tuple(m.shape[1:]) for n, m in maps.items()}
    assert out.shape == (1, 4480, 8, 8)
    # the output is those maps, concatenated in U-Net order, the 4x4 ones resized bilinearly to 8x8
    up = [torch.nn.functional.interpolate(maps[n].float(), size=(8, 8), mode="bilinear", align_corners=False)
          for n in ("down_2", "down_3", "mid")]
    torch.testing.assert_close(out, torch.cat([maps["down_1"].float(), *up], dim=1))
    assert enc.layer_channels == {"down_1": 640, "down_2": 1280, "down_3": 1280, "mid": 1280}
    # the paper's intermediate maps: 8x8x640, 4x4x1280, 4x4x1280, 4x4x1280 (102,400 numbers)
    assert seen == {"down_1": (640, 8, 8), "down_2": (1280, 4, 4), "down_3": (1280, 4, 4), "mid": (1280, 4, 4)}
    assert sum(c * h * w for c, h, w in seen.values()) == 102_400
    assert ran_up == []  # early exit: no up block of the 859 M-parameter U-Net ran
    assert enc.compression_layer(2048)(out).shape == (1, 2048)
