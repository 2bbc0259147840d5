"""Throughput of build-dataset's frame sampling on a long H.264 video.

    python bench/build_dataset.py                 # 5 min, 456x256, 59.94 fps (EPIC frame size)
    python bench/build_dataset.py --minutes 1     # quicker

Prints (1) frames/s for seek-based sampling (what the EPIC source does) vs decoding every
frame of the video to pick the same frames, and (2) frames/s of a whole `build_dataset` run
with 1 and 2 workers on clips of that video, with the ratios. Needs `scr-ft[sample]` (PyAV)
to write the video.
"""

from __future__ import annotations

import argparse
import fractions
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from scr_ft.config.recipe import parse_recipe
from scr_ft.media import VideoReader
from scr_ft.pipeline import build_dataset
from scr_ft.sample_data import epic_row, write_epic_csv, write_video
from scr_ft.sampling import clip_rng, sample_positions

FPS = fractions.Fraction(60000, 1001)


def make_clips(num_frames: int, num_clips: int, seed: int = 0) -> list[tuple[int, int]]:
    """EPIC-like narrations: random 2-8 s clips (1-based annotation frames on the 60 fps grid)."""
    rng = np.random.default_rng(seed)
    clips = []
    for _ in range(num_clips):
        length = int(rng.integers(120, 480))
        start = int(rng.integers(1, num_frames - length - 2))
        clips.append((start, start + length))
    return sorted(clips)


def targets_for(clips: list[tuple[int, int]], fps: float) -> list[list[int]]:
    out = []
    for i, (start, stop) in enumerate(clips):
        positions = sample_positions(stop - start + 1, 4, clip_rng(0, "bench", str(i)))
        out.append([round((start + p - 1) / 60 * fps) for p in positions])
    return out


def bench_seek(video: Path, per_clip: list[list[int]]) -> float:
    t0 = time.perf_counter()
    with VideoReader(str(video)) as reader:
        for targets in per_clip:
            reader.read_at(targets)
    return sum(map(len, per_clip)) / (time.perf_counter() - t0)


def bench_decode_all(video: Path, per_clip: list[list[int]]) -> float:
    import cv2

    wanted = {t for targets in per_clip for t in targets}
    t0 = time.perf_counter()
    cap = cv2.VideoCapture(str(video))
    index, kept = 0, 0
    while cap.grab():
        if index in wanted:
            cap.retrieve()
            kept += 1
        index += 1
    cap.release()
    assert kept == len(wanted), (kept, len(wanted))
    return sum(map(len, per_clip)) / (time.perf_counter() - t0)


def bench_build(root: Path, workers: int, executor: str = "local", clips_per_shard: int = 8) -> tuple[float, list[str]]:
    """frames/s of a whole build of root/ann.csv, and the shards' sha256 (to compare executors)."""
    recipe = parse_recipe({"name": "bench", "clips_per_shard": clips_per_shard, "sources": [{
        "kind": "epic_kitchens_100", "annotations": str(root / "ann.csv"), "media": str(root / "EPIC-KITCHENS"),
        "frames_from": "video"}]}, "<bench>", root)
    t0 = time.perf_counter()
    summary = build_dataset(recipe, root / f"out-{executor}-{workers}", workers=workers, executor=executor,
                            overwrite=True, progress=False)
    return summary["total_rows"] / (time.perf_counter() - t0), [s["sha256"] for s in summary["shards"]]


def long_video(work: Path, minutes: float, width: int = 456, height: int = 256) -> tuple[Path, int]:
    """The EPIC-layout test video of `minutes` at 59.94 fps (written once into `work`)."""
    video = work / "EPIC-KITCHENS" / "P01" / "videos" / "P01_01.MP4"
    num_frames = int(minutes * 60 * FPS)
    if not video.exists():
        t0 = time.perf_counter()
        write_video(video, num_frames, FPS, width, height)
        print(f"wrote {video} ({num_frames} frames, {width}x{height}, H.264 with B-frames) "
              f"in {time.perf_counter() - t0:.1f} s")
    return video, num_frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=5.0)
    parser.add_argument("--clips", type=int, default=48, help="clips sampled (4 frames each)")
    parser.add_argument("--width", type=int, default=456)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--workdir", help="keep the video here (default: a temp folder)")
    args = parser.parse_args()

    work = Path(args.workdir or tempfile.mkdtemp(prefix="scr_ft_bench_"))
    video, num_frames = long_video(work, args.minutes, args.width, args.height)
    clips = make_clips(num_frames, args.clips)
    per_clip = targets_for(clips, float(FPS))
    write_epic_csv(work / "ann.csv", [epic_row(f"P01_01_{i}", a, b, "open drawer") for i, (a, b) in enumerate(clips)])

    seek = bench_seek(video, per_clip)
    full = bench_decode_all(video, per_clip)
    print(f"sampling {sum(map(len, per_clip))} frames from {args.clips} clips of a {args.minutes:g} min video:")
    print(f"  seek-based        {seek:8.1f} frames/s")
    print(f"  decode every frame{full:8.1f} frames/s")
    print(f"  ratio seek / decode-all: {seek / full:.1f}x")
    one, two = bench_build(work, 1)[0], bench_build(work, 2)[0]
    print(f"build_dataset (decode + resize + JPEG + Parquet), {os.cpu_count()} CPUs:")
    print(f"  1 worker  {one:8.1f} frames/s")
    print(f"  2 workers {two:8.1f} frames/s")
    print(f"  ratio 2 / 1 workers: {two / one:.2f}x")


if __name__ == "__main__":
    main()
