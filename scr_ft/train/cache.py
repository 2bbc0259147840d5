"""Latent + text-embedding cache: encode each manifest row once, so no VAE/CLIP runs per step.

Layout, beside the manifest unless --cache-dir says otherwise:

    <data>/latent_cache/<fingerprint>/
      cache.json                   written last: fingerprint, resolution, scaling factor, shard sizes
      shard-00000.safetensors      one per manifest shard, same rows in the same order

Each shard file holds the VAE posterior **mean and std** (fp16, unscaled, 4 x res/8 x res/8), so
training draws a fresh latent sample mean + std * N(0,1) every step exactly as the uncached path
does, and the text encoder's last hidden state per **unique caption of the shard** (fp16,
77 x hidden; frames of one clip share a caption and a shard) with a per-row caption index. The
fingerprint hashes the frozen weights, configs and resolution: a different VAE, text encoder or
resolution gets a different folder, never a stale cache.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import torch

from ..errors import ManifestError
from ..fs import tmp_name, write_json_atomic
from ..manifest import Manifest
from .components import Frozen
from .data import ShardLRU
from .rows import TRAIN_COLUMNS, manifest_pixels, shard_sizes

log = logging.getLogger(__name__)

CACHE_FORMAT_VERSION = 1
CACHE_FILE = "cache.json"
CACHE_SHARD_PATTERN = "shard-{index:05d}.safetensors"


def cache_shard_path(cache_dir: str | Path, index: int) -> Path:
    return Path(cache_dir) / CACHE_SHARD_PATTERN.format(index=index)


def default_cache_dir(data: str | Path, fingerprint: str) -> Path:
    return Path(data) / "latent_cache" / fingerprint


def manifest_identity(manifest: Manifest) -> list[str]:
    return [s["sha256"] for s in manifest.summary["shards"]]


def read_verified_shard(manifest: Manifest, index: int, columns: list[str]):
    """Read a shard's bytes once, check them against manifest.json's sha256, then parse them.

    Raises:
        ManifestError: naming the shard whose bytes changed since the build.
    """
    import hashlib

    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(manifest.shard_paths[index])
    data = path.read_bytes()
    expected = manifest.summary["shards"][index]["sha256"]
    if hashlib.sha256(data).hexdigest() != expected:
        raise ManifestError(f"{path}: sha256 differs from manifest.json (the shard changed or is damaged); "
                            "nothing was cached from it")
    return pq.read_table(pa.BufferReader(data), columns=columns)


def _shard_fingerprint(path: Path) -> str | None:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return (f.metadata() or {}).get("fingerprint")


@torch.no_grad()
def encode_shard(
    manifest: Manifest, index: int, frozen: Frozen, resolution: int, batch: int, device: torch.device
) -> dict[str, torch.Tensor]:
    """Encode one manifest shard: posterior mean/std per row, text states per unique caption."""
    table = read_verified_shard(manifest, index, list(TRAIN_COLUMNS))
    captions = table.column("caption").to_pylist()
    unique: dict[str, int] = {}
    caption_index = torch.tensor([unique.setdefault(c, len(unique)) for c in captions], dtype=torch.int64)
    dtype = next(frozen.vae.parameters()).dtype
    texts = []
    names = list(unique)
    tok = frozen.tokenizer
    for i in range(0, len(names), batch):
        ids = tok(names[i : i + batch], padding="max_length", max_length=tok.model_max_length,
                  truncation=True, return_tensors="pt").input_ids.to(device)
        texts.append(frozen.text_encoder(ids)[0].to(torch.float16).cpu())
    means, stds = [], []
    images = table.column("image")
    for i in range(0, len(captions), batch):
        pixels = torch.stack([manifest_pixels(images[j].as_py(), resolution)
                              for j in range(i, min(i + batch, len(captions)))])
        dist = frozen.vae.encode(pixels.to(device, dtype=dtype)).latent_dist
        means.append(dist.mean.to(torch.float16).cpu())
        stds.append(dist.std.to(torch.float16).cpu())
    if not captions:  # every clip of this shard failed at build time: a legitimate empty shard
        means = stds = [torch.zeros(0, *_latent_shape(frozen, resolution), dtype=torch.float16)]
        texts = [torch.zeros(0, tok.model_max_length, frozen.text_encoder.config.hidden_size, dtype=torch.float16)]
    tensors = {"mean": torch.cat(means), "std": torch.cat(stds), "caption_index": caption_index,
               "text": torch.cat(texts)}
    return {k: v.contiguous() for k, v in tensors.items()}


def _latent_shape(frozen: Frozen, resolution: int) -> tuple[int, int, int]:
    """C x H x W of one image's latent: the VAE halves the side once per block after the first."""
    config = frozen.vae.config
    side = resolution // 2 ** (len(config.block_out_channels) - 1)
    return config.latent_channels, side, side


def build_cache(
    manifest: Manifest,
    frozen: Frozen,
    fingerprint: str,
    cache_dir: str | Path,
    resolution: int,
    device: torch.device,
    rank: int = 0,
    world_size: int = 1,
    batch: int = 32,
) -> int:
    """Encode this rank's missing shards (i % world_size == rank). Returns how many it wrote.

    Shards are written to a temporary name and renamed, so an existing shard file is complete and
    a re-run (after a crash, or on more processes) only does what is missing.
    """
    from safetensors.torch import save_file

    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    if (cache_dir / CACHE_FILE).is_file():
        check_fingerprint(json.loads((cache_dir / CACHE_FILE).read_text()), fingerprint, cache_dir)
    written = 0
    for i in range(rank, len(manifest.shard_paths), world_size):
        path = cache_shard_path(cache_dir, i)
        if path.is_file():
            if _shard_fingerprint(path) != fingerprint:  # a partial cache of another model
                raise ManifestError(f"{path}: encoded with another VAE/text encoder (fingerprint "
                                    f"{_shard_fingerprint(path)}, this model {fingerprint}); use another "
                                    "--cache-dir or delete it")
            continue
        tensors = encode_shard(manifest, i, frozen, resolution, batch, device)
        tmp = path.with_name(tmp_name(path.name))
        save_file(tensors, str(tmp), metadata={"fingerprint": fingerprint, "rows": str(len(tensors["mean"]))})
        os.replace(tmp, path)
        written += 1
        log.info("cached shard %d/%d -> %s", i + 1, len(manifest.shard_paths), path)
    return written


def finalize_cache(manifest: Manifest, cache_dir: str | Path, fingerprint: str, resolution: int,
                   scaling_factor: float, pretrained: str) -> dict[str, Any]:
    """Check every shard file exists and write cache.json (last: its presence marks completion)."""
    cache_dir = Path(cache_dir)
    missing = [i for i in range(len(manifest.shard_paths)) if not cache_shard_path(cache_dir, i).is_file()]
    if missing:
        raise ManifestError(f"{cache_dir}: cache shards missing: {missing[:20]}")
    info = {
        "format_version": CACHE_FORMAT_VERSION,
        "fingerprint": fingerprint,
        "resolution": resolution,
        "scaling_factor": scaling_factor,
        "pretrained": pretrained,
        "latent": "VAE posterior mean and std, fp16, unscaled; text: last hidden state per unique caption",
        "manifest": str(manifest.root),
        "manifest_shards_sha256": manifest_identity(manifest),
        "shard_sizes": shard_sizes(manifest),
    }
    write_json_atomic(cache_dir / CACHE_FILE, info)
    return info


def check_fingerprint(info: dict[str, Any], fingerprint: str, cache_dir: str | Path) -> None:
    """Raises ManifestError when the cache was encoded by another VAE / text encoder / resolution."""
    if info.get("fingerprint") != fingerprint:
        raise ManifestError(f"{cache_dir}: built with another VAE/text encoder or resolution (fingerprint "
                            f"{info.get('fingerprint')}, from {info.get('pretrained')}; this run's is {fingerprint}); "
                            "use another --cache-dir or delete it")


def read_cache_info(cache_dir: str | Path, manifest: Manifest, resolution: int,
                    fingerprint: str | None = None) -> dict[str, Any]:
    """The cache's cache.json, checked against the manifest, resolution and frozen models' fingerprint.

    Raises:
        ManifestError: incomplete cache, or one built from other data, at another resolution or
            with another VAE / text encoder.
    """
    path = Path(cache_dir) / CACHE_FILE
    if not path.is_file():
        raise ManifestError(f"{cache_dir}: no {CACHE_FILE}; run `scr-ft cache-latents` (or train with --cache-latents)")
    info = json.loads(path.read_text())
    if info.get("format_version") != CACHE_FORMAT_VERSION:
        raise ManifestError(f"{path}: format_version {info.get('format_version')!r}, expected {CACHE_FORMAT_VERSION}")
    if info["manifest_shards_sha256"] != manifest_identity(manifest):
        raise ManifestError(f"{path}: built from different manifest shards than {manifest.root}")
    if info["resolution"] != resolution:
        raise ManifestError(f"{path}: built at resolution {info['resolution']}, training asks for {resolution}")
    if fingerprint is not None:
        check_fingerprint(info, fingerprint, cache_dir)
    return info


def cache_latents(data: str, pretrained: str, resolution: int | None = None, cache_dir: str | None = None,
                  batch: int = 32, cpu: bool = False, allow_resize: bool = False) -> Path:
    """`scr-ft cache-latents`: encode a whole manifest in this process; returns the cache folder.

    For many GPUs, `scr-ft train --cache-latents --gpus N` encodes shards on every rank instead.
    """
    from .components import check_pretrained, load_frozen
    from .rows import open_training_manifest, training_resolution

    manifest = open_training_manifest(data)
    resolution = training_resolution(manifest, resolution, allow_resize)  # the side `train` resolves too
    check_pretrained(pretrained)
    device = torch.device("cuda" if torch.cuda.is_available() and not cpu else "cpu")
    frozen = load_frozen(pretrained, device)
    from .components import frozen_fingerprint

    fingerprint = frozen_fingerprint(frozen, resolution)
    out = Path(cache_dir) if cache_dir else default_cache_dir(manifest.root, fingerprint)
    if device.type == "cuda":
        frozen.cast(torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16)
    n = build_cache(manifest, frozen, fingerprint, out, resolution, device, batch=batch)
    finalize_cache(manifest, out, fingerprint, resolution, float(frozen.vae.config.scaling_factor), pretrained)
    log.info("latent cache %s: %d shard(s) written, %d rows", out, n, manifest.num_rows)
    return out


class LatentCacheRows:
    """(shard, row) -> {"mean", "std", "text"} tensors from the cache's safetensors shards."""

    def __init__(self, cache_dir: str | Path, sizes: list[int], lru_shards: int = 4):
        from safetensors import safe_open

        self.shard_sizes = sizes
        self._lru = ShardLRU(lambda i: safe_open(str(cache_shard_path(cache_dir, i)), "pt"), lru_shards)

    def fetch(self, shard: int, rows: list[int]) -> list[dict[str, Any]]:
        f = self._lru.get(shard)
        mean, std, cap = f.get_slice("mean"), f.get_slice("std"), f.get_slice("caption_index")
        text = f.get_slice("text")
        out = []
        for r in rows:
            c = int(cap[r : r + 1][0])
            out.append({"mean": mean[r : r + 1][0], "std": std[r : r + 1][0], "text": text[c : c + 1][0]})
        return out
