"""Frozen encoders behind one interface, and the per-frame feature cache.

Kinds (`EncoderSpec.kind`):
    scr     SCREncoder.from_pretrained(path, preset=...) on any scr-ft export or diffusers SD folder
    sd-vae  the SD-VAE latent baseline: the same folder's VAE posterior mean x scaling factor
    random  the folder's architecture with freshly initialised U-Net and VAE weights (a floor)
    state   no image: the task object's privileged qpos (the harness sanity check, a ceiling)
    pixels  the raw frame average-pooled to a `grid` x `grid` x 3 vector (the classic floor)
    blind   no image and no state: the policy sees proprioception only (does vision matter at all?)

Image scaling, explicitly: every image kind takes the rendered RGB uint8 frame and goes through
SCREncoder's one preprocessing path (`encoder/preprocess.py`): /255 -> [0, 1] (done here, as a
contiguous float tensor), then centre crop,
resize to the encoder's resolution, then x2-1 -> [-1, 1], the range SD's VAE was trained on.

Cache: `<cache>/<key>/<task>__<camera>.safetensors` holds float16 features of every demo frame
(`features` [N, C, h, w]) and `lengths` (frames per episode). The key hashes the encoder's kind,
folder, weight files (size + mtime), resolved config and the demos' fingerprint, so a second run
with the same inputs recomputes nothing and any change recomputes everything it affects.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

KINDS = ("scr", "sd-vae", "random", "state", "pixels", "blind")
MODEL_FREE = ("state", "pixels", "blind")  # kinds that need no model folder
PIXEL_GRID = 8  # `pixels`: side of the average-pooled grid
KIND_OVERRIDES = {"sd-vae": {"timestep": 0}}  # EncoderConfig fields a kind fixes, whatever the preset


@dataclass
class EncoderSpec:
    kind: str = "scr"  # one of KINDS
    path: str = ""  # diffusers folder or hub id (unused by `state`)
    preset: str | None = None  # SCREncoder preset; None: the export's (scr_encoder.json), else the probe suite's
    unet: str | None = None  # a U-Net folder to use instead of the folder's unet/ (training checkpoints)
    name: str = ""  # label in tables; default: the kind
    overrides: dict[str, Any] = field(default_factory=dict)  # EncoderConfig fields, e.g. {"timestep": 10}

    def validate(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"encoder kind {self.kind!r} unknown; choose from {', '.join(KINDS)}")
        if self.kind not in MODEL_FREE and not self.path:
            raise ValueError(f"encoder {self.kind}: needs a model folder or hub id (path)")

    @property
    def label(self) -> str:
        return self.name or self.kind


class FeatureEncoder:
    """encode(uint8 [B,H,W,3] RGB) -> float32 [B, C, h, w]; counts its calls (cache proof)."""

    def __init__(self, spec: EncoderSpec, device: str | None = None, dtype: str | None = None):
        spec.validate()
        self.spec, self.calls, self.frames = spec, 0, 0
        self.scr = None
        if spec.kind in MODEL_FREE:
            self.grid = int(spec.overrides.get("grid", PIXEL_GRID))
            return
        import torch

        from ..encoder import SCREncoder

        # the kind's own settings (the latent baseline is the clean latent), then the caller's
        overrides = {**KIND_OVERRIDES.get(spec.kind, {}), **spec.overrides}
        self.scr = SCREncoder.from_pretrained(spec.path, preset=spec.preset, unet=spec.unet, device=device,
                                              dtype=dtype, **overrides)
        if spec.kind == "random":
            from diffusers import AutoencoderKL, UNet2DConditionModel

            torch.manual_seed(0)
            s = self.scr
            fresh = [UNet2DConditionModel.from_config(s.unet.config), AutoencoderKL.from_config(s.vae.config)]
            for i, m in enumerate(fresh):
                m = m.to(s.device)
                if s.dtype != torch.float32:  # diffusers warns about any cast, so only when needed
                    m = m.to(dtype=s.dtype)
                fresh[i] = m.eval().requires_grad_(False)
            s.unet, s.vae = fresh

    @property
    def is_image(self) -> bool:
        return self.spec.kind not in ("state", "blind")

    def vector_features(self, state: np.ndarray):
        """The non-image kinds' features from the task objects' states [B, k]: `state` keeps them,
        `blind` drops them (an empty [B, 0] vector, so the policy sees proprioception alone)."""
        import torch

        state = np.asarray(state, np.float32)
        return torch.from_numpy(state if self.spec.kind == "state" else state[:, :0].copy())

    @property
    def compression_dim(self) -> int:
        return self.scr.config.compression_dim if self.scr is not None else 0

    def output_shape(self) -> tuple[int, ...]:
        if self.spec.kind == "pixels":
            return (3 * self.grid * self.grid,)
        if self.spec.kind == "sd-vae":
            lat = self.scr.config.resolution // 8
            return (self.scr.vae.config.latent_channels, lat, lat)
        return self.scr.output_shape

    def encode(self, images: np.ndarray, batch: int = 32):
        import torch

        if self.spec.kind == "pixels":
            self.calls += 1
            self.frames += len(images)
            return torch.from_numpy(pool_pixels(images, self.grid))
        out = []
        for i in range(0, len(images), batch):
            # uint8 NHWC -> contiguous float NCHW in [0, 1] (SCREncoder's float input): a permuted
            # (channels-last) tensor makes the CPU convs and GroupNorms ~30x slower
            chunk = torch.from_numpy(np.ascontiguousarray(images[i:i + batch])).permute(0, 3, 1, 2).contiguous()
            chunk = chunk.float().div_(255.0)
            self.calls += 1
            self.frames += len(chunk)
            if self.spec.kind == "sd-vae":
                with torch.no_grad():
                    z = self.scr.latents(chunk)  # preset timestep 0: no noise, posterior mean x scaling
                out.append(z.float().cpu())
            else:
                out.append(self.scr(chunk).float().cpu())
        return torch.cat(out) if out else torch.zeros((0, *self.output_shape()))

    def identity(self) -> dict[str, Any]:
        spec = self.spec
        ident: dict[str, Any] = {"kind": spec.kind}
        if self.spec.kind == "pixels":
            ident["grid"] = self.grid
        if self.scr is not None:
            ident.update(path=_resolved(spec.path), unet=_resolved(spec.unet) if spec.unet else None,
                         config=self.scr.config.to_dict(), weights=_weights_fingerprint(spec.path, spec.unet),
                         dtype=str(self.scr.dtype))
        return ident


def encoder_identity(spec: EncoderSpec, device: str | None = None, dtype: str | None = None) -> dict[str, Any]:
    """What `FeatureEncoder(spec, device, dtype).identity()` gives, read without loading any weights:
    the config as `SCREncoder.from_pretrained` resolves it (the folder's scr_encoder.json, the preset,
    the kind's and the spec's overrides), the dtype it casts to and the weight files' fingerprint. A
    resumed probe whose units are all kept (or a merge) then reads no model."""
    spec.validate()
    ident: dict[str, Any] = {"kind": spec.kind}
    if spec.kind == "pixels":
        ident["grid"] = int(spec.overrides.get("grid", PIXEL_GRID))
    if spec.kind in MODEL_FREE:
        return ident
    import torch

    from ..encoder.config import resolve_config
    from ..encoder.model import model_encoder_file, resolve_dtype

    overrides = {**KIND_OVERRIDES.get(spec.kind, {}), **spec.overrides}
    config = resolve_config(model_encoder_file(spec.path), spec.preset, overrides,
                            source=f"encoder config of {spec.path}")
    config.validate()
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    ident.update(path=_resolved(spec.path), unet=_resolved(spec.unet) if spec.unet else None,
                 config=config.to_dict(), weights=_weights_fingerprint(spec.path, spec.unet),
                 dtype=str(resolve_dtype(dtype, dev)))
    return ident


def pool_pixels(images: np.ndarray, grid: int) -> np.ndarray:
    """uint8 [B, S, S, 3] -> float32 [B, grid * grid * 3] in [0, 1]: block means (OpenCV's area resize)."""
    import cv2

    out = np.empty((len(images), grid * grid * 3), np.float32)
    for k, img in enumerate(images):
        out[k] = cv2.resize(img, (grid, grid), interpolation=cv2.INTER_AREA).reshape(-1) / 255.0
    return out


def _resolved(path: str | None) -> str | None:
    return str(Path(path).resolve()) if path and Path(path).exists() else path


def _weights_fingerprint(path: str, unet: str | None) -> str:
    h = hashlib.sha256()
    for root in (path, unet):
        if root and Path(root).is_dir():
            for f in sorted(Path(root).rglob("*.safetensors")):
                st = f.stat()
                h.update(f"{f.relative_to(root)}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def cache_key(encoder: FeatureEncoder, demos_fingerprint: str) -> str:
    doc = json.dumps({**encoder.identity(), "demos": demos_fingerprint}, sort_keys=True)
    return hashlib.sha256(doc.encode()).hexdigest()[:16]


@dataclass
class TaskFeatures:
    """Everything BC trains on for one task x camera: aligned per-frame arrays."""

    features: Any  # torch float tensor [N, C, h, w] (image kinds) or [N, k] (state)
    proprio: np.ndarray  # [N, 24]
    action: np.ndarray  # [N, 9]
    lengths: list[int]  # frames per episode (episode order = demo file order)
    computed: int = 0  # frames encoded for this call (0: served from the cache)


def demo_features(encoder: FeatureEncoder, demos, task: str, camera: str, cache_dir: str | Path | None,
                  batch: int = 32, limit: int | None = None) -> TaskFeatures:
    """Features of every demo frame of `task` from `camera`, from the cache when present."""
    from safetensors.torch import load_file

    eps = demos.episodes(task, cameras=(camera,) if encoder.is_image else (), limit=limit)
    proprio = np.concatenate([e.proprio for e in eps])
    action = np.concatenate([e.action for e in eps])
    lengths = [len(e.action) for e in eps]
    if not encoder.is_image:
        return TaskFeatures(encoder.vector_features(np.concatenate([e.state for e in eps])), proprio, action, lengths)
    if cache_dir is None:
        return _encoded(encoder, demos, eps, camera, None, batch, proprio, action, lengths)
    from ..lock import FolderLock

    key = cache_key(encoder, demos.fingerprint())
    path = Path(cache_dir) / key / f"{task}__{camera}{'' if limit is None else f'__first{limit}'}.safetensors"

    def cached() -> TaskFeatures | None:
        if path.is_file():
            t = load_file(str(path))
            if t["lengths"].tolist() == lengths:
                return TaskFeatures(t["features"].float(), proprio, action, lengths)
            log.warning("%s: cached episode lengths differ from the demos; recomputing", path)
        return None

    if (hit := cached()) is not None:  # a read needs no lock (nor a writable cache)
        return hit
    # probe units side by side (probe/units.py) take turns: the first encodes, the others read its file
    with FolderLock(path.parent, "probe features", name=f".{path.name}.lock", wait=True):
        hit = cached() if path.is_file() else None
        return hit or _encoded(encoder, demos, eps, camera, path, batch, proprio, action, lengths)


def _encoded(encoder, demos, eps, camera, path, batch, proprio, action, lengths) -> TaskFeatures:
    """Encode the episodes' frames (and cache them at `path`, unless None)."""
    import torch
    from safetensors.torch import save

    from ..fs import write_bytes_atomic, write_json_atomic

    frames = np.concatenate([e.frames(camera) for e in eps])
    feats = encoder.encode(frames, batch=batch)
    if path is not None:
        write_bytes_atomic(path, save({"features": feats.half().contiguous(),
                                       "lengths": torch.tensor(lengths, dtype=torch.int64)}))
        meta = path.parent / "encoder.json"
        if not meta.is_file():
            write_json_atomic(meta, {**encoder.identity(), "demos": demos.fingerprint()})
        feats = feats.half().float()  # what a cached run sees, so both runs train on identical inputs
    return TaskFeatures(feats, proprio, action, lengths, computed=len(frames))
