"""The SCR paper's compression head, defined once: the probe's BC policy and `scr_ft.policy`'s
backbone both build it from here.

    [B, C, s, s] -> Conv3x3(C -> c, no bias, padding 1) -> norm(c) -> ReLU -> Flatten -> [B, c * s * s]

c = out_dim / s^2: the spatial grid is kept, only channels shrink (the OVRL-v2 / VC-1 "compression
layer"; paper's table: 2048 = 32 x 8 x 8, 3072 = 48 x 8 x 8, 8192 = 128 x 8 x 8). `norm`: `group`
(GroupNorm with one group, per frame: the paper's) or `batch` (BatchNorm2d, the SCR authors' code).
"""

from __future__ import annotations

from torch import nn

HEAD_NORMS = ("group", "batch")


def fit_compression_dim(out_dim: int, spatial_size: int) -> int:
    """The nearest size the layer can give at or below `out_dim`: a multiple of spatial_size^2 (at least one
    channel). A probe or policy asked for 2048 on a 4 x 4 grid gets 2048; asked for 100 there, 96."""
    cells = spatial_size * spatial_size
    return max(cells, (out_dim // cells) * cells)


def build_compression_layer(in_channels: int, out_dim: int, spatial_size: int, norm: str = "group") -> nn.Sequential:
    """A fresh, trainable compression layer whose flattened output has exactly `out_dim` numbers.

    Raises:
        ValueError: out_dim is not a multiple of spatial_size^2 (see `fit_compression_dim`), or an
            unknown norm.
    """
    if norm not in HEAD_NORMS:
        raise ValueError(f"head_norm {norm!r} unknown; choose from {', '.join(HEAD_NORMS)}")
    cells = spatial_size * spatial_size
    if out_dim % cells:
        raise ValueError(f"out_dim {out_dim} must be a multiple of spatial_size^2 = {cells} "
                         f"(e.g. {fit_compression_dim(out_dim, spatial_size)})")
    c = out_dim // cells
    return nn.Sequential(
        nn.Conv2d(in_channels, c, kernel_size=3, padding=1, bias=False),
        nn.GroupNorm(1, c) if norm == "group" else nn.BatchNorm2d(c),
        nn.ReLU(inplace=True),
        nn.Flatten(),
    )


def compression_head(map_shape: tuple[int, ...], out_dim: int, norm: str = "group") -> tuple[nn.Sequential, int]:
    """The compression layer for feature maps of `map_shape` ([C, s, s]) and its output size: `out_dim`
    fitted to the grid (`fit_compression_dim`)."""
    c, s = map_shape[0], map_shape[-1]
    dim = fit_compression_dim(out_dim, s)
    return build_compression_layer(c, dim, s, norm), dim
