"""SCRBackbone: a frozen SCR export plus the paper's compression head, as one `torch.nn.Module`.

    images of N cameras -> SCREncoder (frozen, no_grad) -> maps [B, N, C, s, s]
                        -> compression head per camera (trainable) -> [B, N * dim]     (head="compression")
                        -> or the maps themselves, cameras on channels -> [B, N * C, s, s] (head="none")

The module a policy learner trains on: robomimic (`scr_ft.policy.robomimic`), diffusion_policy
(`make_backbone`, a Hydra `_target_`), LeRobot (plugins/lerobot_policy_scr). Its `state_dict` holds
the head only; the frozen encoder comes back from its export, so a checkpoint is
`SCRBackbone(**backbone.spec)` then `load_state_dict` (see docs/integrations.md).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..encoder.head import HEAD_NORMS, compression_head
from ..encoder.model import SCREncoder
from ..encoder.preprocess import to_unit

HEADS = ("compression", "none")


class SCRBackbone(nn.Module):
    """A frozen SCR encoder and, for head="compression", one trainable compression layer per camera.

    Args:
        path_or_hub_id: an scr-ft export (or any diffusers SD folder / hub id), read with
            `SCREncoder.from_pretrained(path, preset=...)`; or an already loaded `SCREncoder`
            (then preset, prompt, device and dtype must be left unset).
        preset: the representation preset (franka_kitchen, metaworld, ...); None: the export's default.
        cameras: how many cameras (int) or their names (a dict input is then matched by name).
        head: "compression" (flat features, the probe's head) or "none" (the frozen maps).
        compression_dim: per-camera output size of the head; None: the preset's (the probe's default,
            2048 for franka_kitchen, 3072 for metaworld), fitted to a multiple of the grid's cells.
        head_norm: "group" (GroupNorm, the paper's) or "batch" (BatchNorm2d, the SCR authors' code).
        shared_head: one compression layer for all cameras instead of one each.
        device, dtype: of the encoder (default CUDA when available, fp16 there); the head is float32
            until `.to(dtype)`.
        prompt: the U-Net's text prompt (prompted presets: the task's text).
        overrides: further EncoderConfig fields for the load (layers=, timestep=, resolution=, ...).

    Raises:
        FileNotFoundError: the export folder does not exist or is not a diffusers SD folder.
        ValueError: an unknown head, head_norm or preset, or cameras < 1.
    """

    def __init__(self, path_or_hub_id: str | Path | SCREncoder, preset: str | None = None, *,
                 cameras: int | Sequence[str] = 1, head: str = "compression", compression_dim: int | None = None,
                 head_norm: str = "group", shared_head: bool = False, device: str | torch.device | None = None,
                 dtype: Any = None, prompt: str | None = None, **overrides: Any):
        super().__init__()
        if head not in HEADS:
            raise ValueError(f"head {head!r} unknown; choose from {', '.join(HEADS)}")
        if head_norm not in HEAD_NORMS:
            raise ValueError(f"head_norm {head_norm!r} unknown; choose from {', '.join(HEAD_NORMS)}")
        if isinstance(cameras, int):
            if cameras < 1:
                raise ValueError(f"cameras: must be >= 1, got {cameras}")
            self.camera_names: tuple[str, ...] | None = None
            self.cameras = cameras
        else:
            names = tuple(str(c) for c in cameras)
            if not names or len(set(names)) != len(names):
                raise ValueError(f"cameras: give a count or distinct names, got {list(names)}")
            self.camera_names, self.cameras = names, len(names)
        if isinstance(path_or_hub_id, SCREncoder):
            given = {k: v for k, v in (("preset", preset), ("prompt", prompt), ("device", device), ("dtype", dtype),
                                       *overrides.items()) if v is not None}
            if given:
                raise ValueError(f"SCRBackbone: {', '.join(given)} apply when loading; the SCREncoder passed is "
                                 "already loaded (give its path instead, or set them on it)")
            self.encoder = path_or_hub_id
        else:
            if prompt is not None:
                overrides["prompt"] = prompt
            self.encoder = SCREncoder.from_pretrained(path_or_hub_id, preset, device=device, dtype=dtype, **overrides)
        self.head_kind, self.head_norm, self.shared_head = head, head_norm, shared_head
        self.map_shape: tuple[int, int, int] = tuple(self.encoder.output_shape)
        if head == "compression":
            wanted = compression_dim or self.encoder.config.compression_dim
            layers = []
            for _ in range(1 if shared_head else self.cameras):
                layer, self.head_dim = compression_head(self.map_shape, wanted, head_norm)
                layers.append(layer)
            self.heads = nn.ModuleList(layers).to(self.encoder.device)
        else:
            self.head_dim = 0
            self.heads = nn.ModuleList()
        # the arguments that rebuild this module (SCRBackbone(**spec), then load_state_dict): the encoder's
        # whole config is pinned, so a changed export default cannot change what the head was trained on
        config = {k: v for k, v in self.encoder.config.to_dict().items() if k != "compression_dim"}
        self.spec = {"path_or_hub_id": self.encoder.source, "preset": self.encoder.preset,
                     "cameras": list(self.camera_names) if self.camera_names else self.cameras, "head": head,
                     "compression_dim": self.head_dim or None, "head_norm": head_norm, "shared_head": shared_head,
                     **config}

    # ------------------------------------------------------------------------------------------
    @property
    def output_shape(self) -> tuple[int, ...]:
        """Per-sample output of `forward`: (N * dim,) for the compression head; the maps (C, s, s), or
        (N * C, s, s) with N > 1 cameras, for head="none"."""
        if self.head_kind == "compression":
            return (self.cameras * self.head_dim,)
        c, h, w = self.map_shape
        return (self.cameras * c, h, w)

    @property
    def device(self) -> torch.device:
        return self.encoder.device

    def train(self, mode: bool = True) -> SCRBackbone:
        super().train(mode)
        self.encoder.train(False)  # frozen: its own train() stays in eval mode too
        return self

    # ------------------------------------------------------------------------------------------
    def _cameras(self, images: Any) -> list[tuple[str, Any]]:
        """The input split into (camera name, batch of that camera)."""
        n, names = self.cameras, self.camera_names
        if isinstance(images, Mapping):
            keys = [str(k) for k in images]
            if names is not None and set(keys) != set(names):
                missing, extra = sorted(set(names) - set(keys)), sorted(set(keys) - set(names))
                raise ValueError(f"images: cameras {list(names)} expected; missing {missing}, unexpected {extra}")
            if len(keys) != n:
                raise ValueError(f"images: {len(keys)} cameras ({', '.join(keys)}) given, the backbone has {n}")
            by_key = {str(k): v for k, v in images.items()}
            return [(k, by_key[k]) for k in (names or keys)]
        labels = list(names or (f"#{i}" for i in range(n)))
        if isinstance(images, (list, tuple)):
            if len(images) != n:
                raise ValueError(f"images: {len(images)} cameras given as a list, the backbone has {n}")
            return list(zip(labels, images, strict=True))
        t = images if isinstance(images, torch.Tensor) else torch.from_numpy(np.asarray(images))
        if t.ndim == 5:
            if t.shape[1] != n:
                raise ValueError(f"images: shape {tuple(t.shape)} has {t.shape[1]} cameras on dim 1, the backbone "
                                 f"has {n} (give [B, {n}, H, W, 3] uint8 or [B, {n}, 3, H, W] float)")
            return [(labels[i], t[:, i]) for i in range(n)]
        if n > 1:
            raise ValueError(f"images: shape {tuple(t.shape)} is one camera, the backbone has {n}: give "
                             f"[B, {n}, ...], a list of {n} batches or a dict camera -> batch")
        return [(labels[0], t)]

    def pixels(self, images: Any) -> tuple[torch.Tensor, int]:
        """The cameras' images cropped and resized like the encoder, camera-major: ([N * B, 3, R, R] in
        [0, 1], B). Raises ValueError naming the camera whose shape or dtype is wrong."""
        res, out, batch = self.encoder.config.resolution, [], None
        for name, x in self._cameras(images):
            try:
                unit = to_unit(x, res, self.encoder.device)
            except (ValueError, TypeError) as e:
                raise ValueError(f"camera {name}: {e}") from None
            if batch is None:
                batch = unit.shape[0]
            elif unit.shape[0] != batch:
                raise ValueError(f"camera {name}: batch of {unit.shape[0]} images, the first camera has {batch}")
            out.append(unit)
        return torch.cat(out), batch

    @torch.no_grad()
    def features(self, images: Any, prompt: str | list[str] | None = None) -> torch.Tensor:
        """The frozen maps `[B, N, C, s, s]` (float32, no gradient) of every camera's images.

        images: uint8 `[B, H, W, 3]` or float `[B, 3, H, W]` in [0, 1] (any H, W); with N > 1 cameras
        `[B, N, ...]` of those, a list of N batches, or a dict camera -> batch.
        prompt: one for all, or B prompts (one per sample, shared by its cameras); default the config's.
        """
        x, b = self.pixels(images)
        if isinstance(prompt, (list, tuple)):
            if len(prompt) != b:
                raise ValueError(f"prompt: {len(prompt)} prompts for {b} samples")
            prompt = list(prompt) * self.cameras
        maps = self.encoder(x, prompt, return_attention=False)
        return maps.reshape(self.cameras, b, *maps.shape[1:]).transpose(0, 1)

    def head(self, maps: torch.Tensor) -> torch.Tensor:
        """Maps `[B, N, C, s, s]` (or `[B, C, s, s]` with one camera) -> the output (see output_shape)."""
        if maps.ndim == 4 and self.cameras == 1:
            maps = maps[:, None]
        if maps.ndim != 5 or tuple(maps.shape[1:]) != (self.cameras, *self.map_shape):
            raise ValueError(f"head: maps of shape {tuple(maps.shape)}, expected [B, {self.cameras}, "
                             f"{', '.join(map(str, self.map_shape))}]")
        if self.head_kind == "none":
            return maps.flatten(1, 2) if self.cameras > 1 else maps[:, 0]
        weight = self.heads[0][0].weight
        maps = maps.to(weight.dtype)
        if self.shared_head:
            b = maps.shape[0]
            return self.heads[0](maps.flatten(0, 1)).reshape(b, -1)  # one call: BatchNorm sees every camera
        return torch.cat([layer(maps[:, i]) for i, layer in enumerate(self.heads)], dim=1)

    def forward(self, images: Any, prompt: str | list[str] | None = None) -> torch.Tensor:
        """images (see `features`) -> `[B, *output_shape]`; gradients reach the head only."""
        return self.head(self.features(images, prompt))


def make_backbone(path: str, preset: str | None = None, *, cameras: int | Sequence[str] = 1,
                  compression_dim: int | None = None, head_norm: str = "group", shared_head: bool = False,
                  device: str | None = None, dtype: str | None = None, prompt: str | None = None,
                  **overrides: Any) -> SCRBackbone:
    """An SCRBackbone with the compression head: a flat vector per sample, the shape diffusion_policy's
    MultiImageObsEncoder concatenates (`rgb_model: {_target_: scr_ft.policy.make_backbone, path: ...}`);
    `overrides`: EncoderConfig fields (layers=, timestep=, resolution=, ...)."""
    return SCRBackbone(path, preset, cameras=cameras, head="compression", compression_dim=compression_dim,
                       head_norm=head_norm, shared_head=shared_head, device=device, dtype=dtype, prompt=prompt,
                       **overrides)
