"""Fixtures for training tests: a tiny SD-like pipeline and tiny fixed manifests (CPU, offline)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from scr_ft.manifest.writer import finalize, write_shard

CAPTIONS = ["Human hand opens a drawer", "Robot hand picks up the red cup", "Human hand cuts an onion",
            "Robot hand pushes the blue block"]


def make_rows(n: int, image_size: int, seed: int = 0, start: int = 0) -> list[dict]:
    """n rows of ROW_SCHEMA; images are smooth colour patterns tied to the caption (learnable)."""
    rng = np.random.default_rng(seed)
    rows = []
    yy, xx = np.mgrid[0:image_size, 0:image_size] / image_size
    for i in range(start, start + n):
        k = i % len(CAPTIONS)
        base = np.stack([np.sin(6 * xx + k), np.cos(5 * yy - k), np.sin(4 * (xx + yy) * (k + 1))], -1)
        img = ((base * 0.5 + 0.5) * 220 + rng.normal(0, 8, base.shape)).clip(0, 255).astype(np.uint8)
        ok, jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        data = jpeg.tobytes()
        rows.append({
            "sample_id": f"bridge_v2:clip{i // 4}:{i % 4}", "source": "bridge_v2", "clip_id": f"clip{i // 4}",
            "frame_index": i % 4, "timestamp_s": 0.1 * (i % 4), "caption": CAPTIONS[k],
            "embodiment": CAPTIONS[k].split()[0] + " hand", "text": " ".join(CAPTIONS[k].split()[2:]),
            "image": data, "width": image_size, "height": image_size,
            "image_sha256": hashlib.sha256(data).hexdigest(), "media_path": f"clip{i // 4}.mp4",
            "media_frame": i % 4, "clip_num_frames": 30,
        })
    return rows


def write_manifest(root: Path, rows_per_shard: list[int], image_size: int = 64, seed: int = 0) -> Path:
    start = 0
    for index, n in enumerate(rows_per_shard):
        write_shard(root, index, make_rows(n, image_size, seed, start), [])
        start += n
    finalize(root, len(rows_per_shard), info={"image_size": image_size})
    return root


@pytest.fixture(scope="session")
def make_manifest():
    """The factory itself: make_manifest(root, rows_per_shard, image_size=64)."""
    return write_manifest


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory) -> Path:
    from scr_ft.models import build_tiny_pipeline

    out = tmp_path_factory.mktemp("tiny") / "pipe"
    build_tiny_pipeline(out, seed=0)
    return out


@pytest.fixture(scope="session")
def manifest(tmp_path_factory) -> Path:
    """40 rows in 3 uneven shards, 64 px."""
    return write_manifest(tmp_path_factory.mktemp("data") / "manifest", [16, 16, 8])


@pytest.fixture(autouse=True)
def _fresh_accelerate_state():
    """accelerate keeps process-global state; each in-process run must start from scratch."""
    yield
    from accelerate.state import AcceleratorState, GradientState, PartialState

    AcceleratorState._reset_state(reset_partial_state=True)
    GradientState._reset_state()
    PartialState._reset_state()
