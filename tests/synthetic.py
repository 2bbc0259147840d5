"""Synthetic manifests for tests and benchmarks: smooth colour patterns, one per caption.

The images are a learnable function of their caption, so a few dozen rows show a falling loss.
Written with the real manifest writer, so they are complete manifests in every respect.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from scr_ft.manifest.writer import finalize, write_shard

CAPTIONS = ["Human hand opens a drawer", "Robot hand picks up the red cup", "Human hand cuts an onion",
            "Robot hand pushes the blue block"]


def make_rows(n: int, image_size: int, seed: int = 0, start: int = 0) -> list[dict]:
    """n rows of ROW_SCHEMA; images are smooth colour patterns tied to the caption (learnable)."""
    import cv2

    rng = np.random.default_rng(seed)
    rows = []
    yy, xx = np.mgrid[0:image_size, 0:image_size] / image_size
    for i in range(start, start + n):
        k = i % len(CAPTIONS)
        base = np.stack([np.sin(6 * xx + k), np.cos(5 * yy - k), np.sin(4 * (xx + yy) * (k + 1))], -1)
        img = ((base * 0.5 + 0.5) * 220 + rng.normal(0, 8, base.shape)).clip(0, 255).astype(np.uint8)
        ok, jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        if not ok:
            raise RuntimeError("cv2.imencode failed")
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


def write_synthetic_manifest(root: str | Path, rows_per_shard: list[int], image_size: int = 64, seed: int = 0) -> Path:
    """Write a complete manifest of `sum(rows_per_shard)` synthetic rows; returns its folder."""
    root, start = Path(root), 0
    for index, n in enumerate(rows_per_shard):
        write_shard(root, index, make_rows(n, image_size, seed, start), [])
        start += n
    finalize(root, len(rows_per_shard), info={"image_size": image_size})
    return root


if __name__ == "__main__":  # python -m tests.synthetic OUT [ROWS] [SIZE]: a demo manifest
    import sys

    out, rows, size = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 256, int(sys.argv[3]) if len(sys.argv) > 3 else 256
    print(write_synthetic_manifest(out, [min(64, rows - i) for i in range(0, rows, 64)], image_size=size))
