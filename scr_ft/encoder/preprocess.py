"""Image input of the encoder, defined once.

Accepted: uint8 `[B,H,W,3]` (or one `[H,W,3]`), numpy or torch, RGB; or float `[B,3,H,W]` in [0, 1].
Each image is centre-cropped to a square (its shorter side), resized to `resolution x resolution`
(bilinear, antialiased), and scaled to [-1, 1], the range SD's VAE was trained on.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F


def _as_float_nchw(images: Any) -> torch.Tensor:
    if isinstance(images, (list, tuple)):
        raise TypeError("images: pass one array/tensor [B,H,W,3] uint8 or [B,3,H,W] float, not a list")
    t = images if isinstance(images, torch.Tensor) else torch.from_numpy(np.asarray(images))
    if t.dtype == torch.uint8:
        if t.ndim == 3:
            t = t[None]
        if t.ndim != 4 or t.shape[-1] != 3:
            raise ValueError(f"images: uint8 input must be [B,H,W,3] RGB, got shape {tuple(t.shape)}")
        # contiguous NCHW: a channels-last view made the CPU convolutions and GroupNorms ~30x slower
        return t.permute(0, 3, 1, 2).contiguous().float() / 255.0
    if not t.is_floating_point():
        raise ValueError(f"images: dtype {t.dtype} not supported; use uint8 [B,H,W,3] or float [B,3,H,W] in [0,1]")
    if t.ndim == 3:
        t = t[None]
    if t.ndim != 4 or t.shape[1] != 3:
        raise ValueError(f"images: float input must be [B,3,H,W] in [0,1], got shape {tuple(t.shape)}")
    return t.float()


def to_unit(images: Any, resolution: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """Images -> `[B, 3, resolution, resolution]` float32 in [0, 1] on `device` (cropped and resized;
    `to_pixels` of it is `to_pixels` of the images: a square input at `resolution` is not resized again).

    Raises:
        ValueError: an unsupported shape or dtype.
    """
    x = _as_float_nchw(images).to(device)
    h, w = x.shape[-2:]
    side = min(h, w)
    # crop the central square first: cheaper, and no pixel outside it bleeds in through the filter
    top, left = (h - side) // 2, (w - side) // 2
    x = x[..., top:top + side, left:left + side]
    if side != resolution:
        x = F.interpolate(x, size=(resolution, resolution), mode="bilinear", align_corners=False, antialias=True)
    return x.clamp(0, 1)


def to_pixels(images: Any, resolution: int, device: torch.device | str = "cpu",
              dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Images -> `[B, 3, resolution, resolution]` in [-1, 1] on `device`.

    Raises:
        ValueError: an unsupported shape or dtype.
    """
    return (to_unit(images, resolution, device) * 2 - 1).to(dtype)
