"""Image input of the encoder, defined once.

Accepted: uint8 `[B,H,W,3]` (or one `[H,W,3]`), numpy or torch, RGB; or float `[B,3,H,W]` in [0, 1].
Each image is resized so its shorter side is `resolution` (bilinear, antialiased), centre-cropped
to `resolution x resolution`, and scaled to [-1, 1], the range SD's VAE was trained on.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F


def _as_float_nchw(images: Any) -> torch.Tensor:
    if isinstance(images, (list, tuple)):
        raise TypeError("images: pass one array/tensor [B,H,W,3] uint8 or [B,3,H,W] float, not a list")
    t = images if isinstance(images, torch.Tensor) else torch.from_numpy(__import__("numpy").asarray(images))
    if t.dtype == torch.uint8:
        if t.ndim == 3:
            t = t[None]
        if t.ndim != 4 or t.shape[-1] != 3:
            raise ValueError(f"images: uint8 input must be [B,H,W,3] RGB, got shape {tuple(t.shape)}")
        return t.permute(0, 3, 1, 2).float() / 255.0
    if not t.is_floating_point():
        raise ValueError(f"images: dtype {t.dtype} not supported; use uint8 [B,H,W,3] or float [B,3,H,W] in [0,1]")
    if t.ndim == 3:
        t = t[None]
    if t.ndim != 4 or t.shape[1] != 3:
        raise ValueError(f"images: float input must be [B,3,H,W] in [0,1], got shape {tuple(t.shape)}")
    return t.float()


def to_pixels(images: Any, resolution: int, device: torch.device | str = "cpu",
              dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Images -> `[B, 3, resolution, resolution]` in [-1, 1] on `device`.

    Raises:
        ValueError: an unsupported shape or dtype.
    """
    x = _as_float_nchw(images).to(device)
    h, w = x.shape[-2:]
    scale = resolution / min(h, w)
    nh, nw = max(resolution, round(h * scale)), max(resolution, round(w * scale))
    if (nh, nw) != (h, w):
        x = F.interpolate(x, size=(nh, nw), mode="bilinear", align_corners=False, antialias=True)
    top, left = (nh - resolution) // 2, (nw - resolution) // 2
    x = x[..., top:top + resolution, left:left + resolution]
    return (x.clamp(0, 1) * 2 - 1).to(dtype)
