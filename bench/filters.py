"""Cost of the recipe filters' measures per frame, and of the near-duplicate pass per row.

    OMP_NUM_THREADS=1 python bench/filters.py              # 256 px frames (the default image_size)
    OMP_NUM_THREADS=1 python bench/filters.py --rows 200000

Every row of a manifest is measured (the columns are always written), so this is what each
stored frame costs whether or not a recipe filters. The measures are timed in interleaved rounds
next to the JPEG encode every row already pays, one thread; the table gives the median and the
spread (min-max) of the per-round means, with the machine's load. The pass after the build is
timed on random 64-bit hashes with 10% near copies.
"""

from __future__ import annotations

import argparse
import os
import random
import statistics
import time

import cv2
import numpy as np

from scr_ft.media import encode_jpeg
from scr_ft.media.quality import frame_quality, perceptual_hash
from scr_ft.pipeline.dedup import find_near_duplicates


def frames(n: int, size: int, seed: int = 0) -> list[np.ndarray]:
    """Textured BGR frames: blurred noise plus a few rectangles (edges for the Laplacian)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        img = cv2.GaussianBlur(rng.integers(0, 255, (size, size, 3), dtype=np.uint8), (0, 0), 3)
        for _ in range(4):
            x, y = rng.integers(0, size - 40, 2)
            cv2.rectangle(img, (int(x), int(y)), (int(x) + 40, int(y) + 30), rng.integers(0, 255, 3).tolist(), -1)
        out.append(img)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=256, help="frame side (the recipe's image_size)")
    ap.add_argument("--frames", type=int, default=64, help="frames per round")
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--rows", type=int, default=100_000, help="rows for the near-duplicate pass")
    ap.add_argument("--bits", type=int, default=4, help="phash_hamming of the pass")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    imgs = frames(args.frames, args.size)
    greys = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in imgs]
    steps = {
        "laplacian_var (blur)": lambda i: cv2.Laplacian(greys[i], cv2.CV_64F).var(),
        "mean_luma (exposure)": lambda i: greys[i].mean(),
        "phash (imagehash)": lambda i: perceptual_hash(greys[i]),
        "all three (frame_quality)": lambda i: frame_quality(imgs[i]),
        "JPEG encode q95 (every row)": lambda i: encode_jpeg(imgs[i], 95),
    }
    times = {name: [] for name in steps}
    for _ in range(args.rounds):  # interleaved: each round times every step on the same frames
        for name, fn in steps.items():
            t = time.perf_counter()
            for i in range(len(imgs)):
                fn(i)
            times[name].append((time.perf_counter() - t) / len(imgs) * 1e3)
    print(f"load: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f} (1/5/15 min), "
          f"{os.cpu_count()} CPUs, OpenCV threads 1, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}")
    print(f"per frame, {args.size}x{args.size}, {args.frames} frames x {args.rounds} rounds:")
    print(f"{'measure':<30}{'median ms':>10}{'min-max':>16}")
    for name, ts in times.items():
        print(f"{name:<30}{statistics.median(ts):>10.3f}{f'{min(ts):.3f}-{max(ts):.3f}':>16}")

    rng = random.Random(0)
    hashes = []
    for _ in range(args.rows):
        if hashes and rng.random() < 0.1:
            h = rng.choice(hashes) ^ (1 << rng.randrange(64))  # a near copy, 1 bit away
        else:
            h = rng.getrandbits(64)
        hashes.append(h)
    ids, sources = [f"s{i}" for i in range(args.rows)], ["x"] * args.rows
    t = time.perf_counter()
    marks = find_near_duplicates(ids, sources, hashes, args.bits, per_source=False)
    dt = time.perf_counter() - t
    print(f"near-duplicate pass (phash_hamming {args.bits}, scope dataset): {args.rows} rows in {dt:.2f} s = "
          f"{dt / args.rows * 1e6:.1f} us/row, {sum(m is not None for m in marks)} marked")


if __name__ == "__main__":
    main()
