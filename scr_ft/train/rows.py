"""Row sources for training: manifest JPEGs (decoded per step) or the latent cache.

Images are fed to the VAE in [-1, 1], RGB, channels first: the scaling SD's VAE was trained with.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from ..errors import ClipError, ManifestError
from ..manifest import Manifest
from ..media.image import decode_image, resize_center_crop
from ..types import PAPER_IMAGE_SIZE
from .data import ShardLRU

log = logging.getLogger(__name__)

TRAIN_COLUMNS = {"image": pa.binary(), "caption": pa.string()}


def local_manifest(data: str | Path) -> Path:
    """`data` itself when it is a local folder. A remote manifest (s3://, gs://, http(s)://) is
    copied to its local shard cache, SCR_FT_CACHE_DIR/manifests/<sha256 of the URL>/: manifest.json
    and every shard, each checked against manifest.json's sha256 as it arrives. A shard already
    there with the right sha256 is not fetched again (a resumed run, the ranks after the launcher),
    so training reads the very bytes, in the very order, that a local copy would give.

    Raises:
        ManifestError: no manifest.json there, or a shard whose bytes differ from its sha256.
    """
    import hashlib
    import json

    from .. import fs, settings
    from ..fs import sha256_file, write_bytes_atomic
    from ..manifest import schema

    if not fs.is_remote(data):
        return Path(fs.local_path(str(data)))
    url = str(data).rstrip("/")
    local = settings.cache_dir() / "manifests" / hashlib.sha256(url.encode()).hexdigest()[:32]
    try:
        summary_bytes = fs.read_bytes(f"{url}/{schema.SUMMARY_FILE}")
        summary = json.loads(summary_bytes)
        shards = summary["shards"]
    except FileNotFoundError as e:
        raise ManifestError(f"--data {url}: no {schema.SUMMARY_FILE} there (not a complete manifest)") from e
    except (ValueError, KeyError, TypeError) as e:
        raise ManifestError(f"--data {url}/{schema.SUMMARY_FILE}: not a manifest summary ({e})") from e
    except fs.RemoteReadError as e:
        raise ManifestError(f"--data {url}: {e}") from e
    fetched = 0
    for entry in shards:
        rel = str(entry.get("file", ""))
        try:
            target = fs.inside(url, rel) if rel else None
        except fs.PathEscape:
            target = None
        if target is None:
            raise ManifestError(f"--data {url}/{schema.SUMMARY_FILE}: shard path {rel!r} leaves the manifest")
        dest = local / rel
        if dest.is_file() and sha256_file(dest) == entry.get("sha256"):
            continue
        try:
            digest = fs.download(target, dest)
        except (OSError, fs.RemoteReadError) as e:
            raise ManifestError(f"--data {url}: cannot fetch {rel} ({e})") from e
        if digest != entry.get("sha256"):
            dest.unlink(missing_ok=True)
            raise ManifestError(f"{target}: sha256 differs from manifest.json (the shard changed or is damaged); "
                                "rebuild the manifest")
        fetched += 1
    write_bytes_atomic(local / schema.SUMMARY_FILE, summary_bytes)  # last: the copy is whole
    log.info("--data %s: %d shards fetched, %d already in the local shard cache %s", url, fetched,
             len(shards) - fetched, local)
    return local


def open_training_manifest(path: str | Path) -> Manifest:
    """Open a manifest and check, before any model is loaded, that it can feed training.

    A remote manifest is read from its local shard cache (`local_manifest`).

    Raises:
        ManifestError: missing folder, incomplete or empty manifest, or columns of the wrong type.
    """
    root = local_manifest(path)
    if not root.is_dir():
        raise ManifestError(f"--data {root}: no such folder (build one with `scr-ft build-dataset`)")
    manifest = Manifest(root)
    if manifest.num_rows == 0 or not manifest.shard_paths:
        raise ManifestError(f"--data {root}: the manifest has 0 rows; nothing to train on")
    for shard, entry in zip(manifest.shard_paths, manifest.summary["shards"]):
        if not shard.is_file():
            raise ManifestError(f"--data {root}: shard {shard} is listed in manifest.json but missing")
        try:  # the footer only: a truncated or overwritten shard fails here, not mid-run in a loader
            rows = pq.read_metadata(shard).num_rows
        except (OSError, pa.ArrowException) as e:
            raise ManifestError(f"--data {root}: shard {shard} is not a readable Parquet file ({e}); "
                                "rebuild the manifest") from e
        if rows != entry.get("rows"):
            raise ManifestError(f"--data {root}: shard {shard} holds {rows} rows, manifest.json says "
                                f"{entry.get('rows')}")
    schema = pq.read_schema(manifest.shard_paths[0])
    problems = []
    for name, typ in TRAIN_COLUMNS.items():
        if name not in schema.names:
            problems.append(f"column {name!r} is missing")
        elif not schema.field(name).type.equals(typ) and not (
            typ == pa.binary() and schema.field(name).type == pa.large_binary()
        ):
            problems.append(f"column {name!r} has type {schema.field(name).type}, expected {typ}")
    if problems:
        raise ManifestError(
            f"--data {root}: {manifest.shard_paths[0].name} does not have the training schema: "
            + "; ".join(problems)
        )
    return manifest


def training_resolution(manifest: Manifest, resolution: int | None = None, allow_resize: bool = False) -> int:
    """The side training resizes to: `resolution`, or the manifest's `image_size` when unset.

    A manifest's image_size is what its recipe chose, so it is carried forward rather than typed
    again; a different `resolution` resizes every image on every read (upsampling blurs what the
    U-Net learns from) and is refused unless `allow_resize`, and then still logged.

    Raises:
        ManifestError: `resolution` disagrees with the manifest's image_size and not `allow_resize`.
    """
    size = manifest.summary.get("image_size")
    size = size if isinstance(size, int) and not isinstance(size, bool) else None
    if resolution is None:
        return size or PAPER_IMAGE_SIZE  # a manifest that records no image_size
    if size is None or size == resolution:
        return resolution
    message = (f"--data {manifest.root}: its images are {size} px (manifest.json image_size) but --resolution is "
               f"{resolution}: every image would be {'up' if size < resolution else 'down'}sampled "
               f"{max(size, resolution) / min(size, resolution):.2g}x")
    if not allow_resize:
        raise ManifestError(f"{message}. Drop --resolution to train at {size}, rebuild the manifest with "
                            f"image_size: {resolution}, or pass --allow-resize")
    log.warning("%s (--allow-resize)", message)
    return resolution


def shard_sizes(manifest: Manifest) -> list[int]:
    return [int(s["rows"]) for s in manifest.summary["shards"]]


def lru_size(sizes: list[int], shuffle_buffer: int, cap: int = 16) -> int:
    """Shards a shuffle buffer spans, plus the one being entered and one spare."""
    typical = max(1, sorted(sizes)[len(sizes) // 2])
    return max(2, min(cap, -(-shuffle_buffer // typical) + 2))


def manifest_pixels(jpeg: bytes, resolution: int) -> torch.Tensor:
    """A manifest JPEG as the VAE's input: float tensor (3, res, res) in [-1, 1], RGB.

    Decoded and centre-cropped/resized by `media.image` (the functions that wrote the manifest);
    a manifest image is already square, so this is one resize (none when image_size == resolution).

    Raises:
        ManifestError: the bytes are not a decodable, complete image.
    """
    try:
        bgr = resize_center_crop(decode_image(jpeg, "manifest image"), resolution)
    except ClipError as e:
        raise ManifestError(f"{e.detail} (reason {e.reason}); rebuild or verify the manifest "
                            "(scr-ft inspect --verify)") from e
    rgb = np.ascontiguousarray(bgr[:, :, ::-1])
    return torch.from_numpy(rgb).permute(2, 0, 1).float().div_(127.5).sub_(1.0)


class ManifestImageRows:
    """(shard, row) -> {"image": JPEG bytes, "caption": str}, shards read whole and kept in an LRU."""

    def __init__(self, manifest: Manifest, lru_shards: int = 4):
        # lru_shards should cover the shards one shuffle buffer spans (see lru_size)
        self.manifest = manifest
        self.shard_sizes = shard_sizes(manifest)
        self._lru = ShardLRU(lambda i: manifest.read_shard(i, list(TRAIN_COLUMNS)), lru_shards)

    def fetch(self, shard: int, rows: list[int]) -> list[dict[str, Any]]:
        table = self._lru.get(shard).take(pa.array(rows, type=pa.int64()))
        return table.to_pylist()


class KeptRows:
    """A row source restricted to some rows of each shard (the rows not marked as near duplicates)."""

    def __init__(self, source: Any, kept: list[np.ndarray]):
        self.source, self.kept = source, kept
        self.shard_sizes = [len(k) for k in kept]

    def fetch(self, shard: int, rows: list[int]) -> list[dict[str, Any]]:
        return self.source.fetch(shard, [int(self.kept[shard][r]) for r in rows])


def rows_without_duplicates(manifest: Manifest) -> list[np.ndarray] | None:
    """Per shard, the rows whose `duplicate_of` is empty; None when the manifest marks no row
    (no near-duplicate filter, or a format-1 manifest), so the common case reads nothing."""
    if not manifest.summary.get("total_duplicate_rows"):
        return None
    return [np.flatnonzero(manifest.read_shard(i, ["duplicate_of"]).column("duplicate_of").is_null()
                           .to_numpy(zero_copy_only=False))
            for i in range(len(manifest.shard_paths))]


class ImageTransform:
    """Decode + resize the image and tokenize the caption (run in loader workers)."""

    def __init__(self, tokenizer, resolution: int):
        self.tokenizer, self.resolution = tokenizer, resolution

    def __call__(self, row: dict[str, Any]) -> dict[str, torch.Tensor]:
        ids = self.tokenizer(
            row["caption"], padding="max_length", max_length=self.tokenizer.model_max_length,
            truncation=True, return_tensors="pt",
        ).input_ids[0]
        return {"pixels": manifest_pixels(row["image"], self.resolution), "input_ids": ids}


def cached_transform(row: dict[str, Any]) -> dict[str, Any]:
    return row  # cache rows are already tensors
