"""Build throughput at the decode floor, and the paper-mix budget it implies.

    python bench/build_dataset.py --workdir /tmp/scr_ft_bench      # 2 min 1080p video, written once
    python bench/build_dataset.py --rounds 1 --minutes 0.5          # quicker, noisier
    python bench/build_dataset.py --width 1280 --height 720 --segments 23 --no-small   # held-out style: 720p, 1 target in 78 frames

EPIC part: one 1920x1080 59.94 fps H.264 video, GOP 30 with 2 B-frames (what EPIC's GoPro files
look like), `--segments` narrations of 2-8 s, 4 frames each from the middle third. Three
frames/s/core figures, measured interleaved in one run (`--rounds` rounds, every decoder on one
thread):
  scr-ft        a whole `build_dataset` (decode + crop/resize + JPEG + Parquet), inline worker
  scr-ft-noskip the same build with H.264's non-reference frames decoded too (the reader before it
                skipped them between targets); its shards must be hash-equal to scr-ft's
  decode-all    PyAV decoding every frame of the video, converting only the sampled ones
  keyframe-seek a reference reader: one open per video; for each target, seek to the keyframe
                before it and decode forward; no work shared between targets
and, as the measurement behind PyAV: `opencv-seek`, OpenCV's CAP_PROP_POS_FRAMES seek (forward
decoding for targets within 24 frames), the reader scr-ft used before.
Every figure checks that it got the right frames (they encode their index).

SS-v2 and Bridge parts: per-clip cost of a whole build of 3.5 s 427x240 VP9 WebMs and of
640x480 JPEG trajectories. The budget table multiplies these per-frame / per-clip costs by the
paper mix's counts (`data_recipes/scr_ft_mix.yaml`) for one 16-core node; it divides by nodes.
"""

from __future__ import annotations

import argparse
import fractions
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import av
import cv2
import numpy as np

from scr_ft.config.recipe import parse_recipe
from scr_ft.executors import make_executor
from scr_ft.media import to_bgr
from scr_ft.media import video as video_module
from scr_ft.pipeline import build_dataset
from scr_ft.sample_data import (
    decode_index,
    epic_row,
    ssv2_entry,
    write_bridge_traj,
    write_epic_csv,
    write_video,
)
from scr_ft.sampling import clip_rng, sample_positions

FPS = fractions.Fraction(60000, 1001)
# The paper mix (data_recipes/scr_ft_mix.yaml): clips per source, 4 frames each.
MIX = {"epic_kitchens_100": 76_885, "ssv2": 193_690, "bridge_v2": 50_365}


def pin_threads() -> str:
    # one decoding thread everywhere: PyAV's thread_count is set per stream, OpenCV's here
    cv2.setNumThreads(1)
    return f"1 thread per decoder, OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']}"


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
    """Video frames scr-ft reads for each clip (same sampler and seed as the bench recipe)."""
    out = []
    for i, (start, stop) in enumerate(clips):
        positions = sample_positions(stop - start + 1, 4, clip_rng(0, "epic_kitchens_100", f"P01_01_{i}"))
        out.append([round((start + p - 1) / 60 * fps) for p in positions])
    return out


def _open(video: Path):
    container = av.open(str(video))
    stream = container.streams.video[0]
    stream.codec_context.thread_count = 1
    return container, stream


def _index(stream, pts: int) -> int:
    return round((pts - (stream.start_time or 0)) * float(stream.time_base) * float(stream.average_rate))


def _check(frames: dict[int, np.ndarray]) -> None:
    wrong = {t: decode_index(f) for t, f in frames.items() if decode_index(f) != t}
    assert not wrong, f"wrong frames (target: got) {wrong}"


def bench_keyframe_seek(video: Path, per_clip: list[list[int]]) -> float:
    """Reference: for every target, seek to the keyframe at or before it and decode forward."""
    t0 = time.perf_counter()
    container, stream = _open(video)
    tb, start, fps = float(stream.time_base), stream.start_time or 0, float(stream.average_rate)
    got = {}
    for targets in per_clip:
        for t in sorted(targets):
            container.seek(round(start + t / fps / tb), stream=stream, backward=True)
            for frame in container.decode(stream):
                if frame.pts is not None and _index(stream, frame.pts) == t:
                    got[t] = to_bgr(frame)
                    break
    container.close()
    dt = time.perf_counter() - t0
    _check(got)
    return sum(map(len, per_clip)) / dt


def bench_decode_all(video: Path, per_clip: list[list[int]]) -> float:
    wanted = {t for targets in per_clip for t in targets}
    t0 = time.perf_counter()
    container, stream = _open(video)
    got = {}
    for frame in container.decode(stream):
        index = _index(stream, frame.pts)
        if index in wanted:
            got[index] = to_bgr(frame)
    container.close()
    dt = time.perf_counter() - t0
    assert got.keys() == wanted
    _check(got)
    return sum(map(len, per_clip)) / dt


def bench_opencv_seek(video: Path, per_clip: list[list[int]]) -> float:
    """OpenCV's frame seek, as scr-ft's reader used it: CAP_PROP_POS_FRAMES unless within 24 frames."""
    t0 = time.perf_counter()
    cap = cv2.VideoCapture(str(video), cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
    nxt, got = 0, {}
    for targets in per_clip:
        for t in sorted(set(targets)):
            if not nxt <= t <= nxt + 24:
                cap.set(cv2.CAP_PROP_POS_FRAMES, t)
                nxt = t
            while nxt < t:
                cap.grab()
                nxt += 1
            ok, frame = cap.read()
            assert ok
            nxt += 1
            got[t] = frame
    cap.release()
    dt = time.perf_counter() - t0
    _check(got)
    return sum(map(len, per_clip)) / dt


def _recipe(root: Path, source: dict, clips_per_shard: int = 256):
    return parse_recipe({"name": "bench", "clips_per_shard": clips_per_shard, "sources": [source]}, "<bench>", root)


def bench_build(root: Path, workers: int, executor: str = "local", clips_per_shard: int = 256,
                source: dict | None = None) -> tuple[float, list[str]]:
    """frames/s of a whole build (EPIC of root/ann.csv unless `source`), and the shards' sha256."""
    source = source or {"kind": "epic_kitchens_100", "annotations": str(root / "ann.csv"),
                        "media": str(root / "EPIC-KITCHENS"), "frames_from": "video"}
    recipe = _recipe(root, source, clips_per_shard)
    t0 = time.perf_counter()
    summary = build_dataset(recipe, root / f"out-{executor}-{workers}-{source['kind']}",
                            make_executor(executor, workers), overwrite=True, progress=False)
    dt = time.perf_counter() - t0
    assert summary["total_rows"] > 0, summary
    return summary["total_rows"] / dt, [s["sha256"] for s in summary["shards"]]


def check_rows(out: Path) -> int:
    """Every row's frame against its pixels (the frames encode their index); returns the row count."""
    from scr_ft.manifest import Manifest

    n = 0
    for row in Manifest(out).rows():
        img = cv2.imdecode(np.frombuffer(row["image"], np.uint8), cv2.IMREAD_COLOR)
        assert decode_index(img) == row["media_frame"], (row["sample_id"], decode_index(img), row["media_frame"])
        n += 1
    return n


def bench_build_noskip(root: Path) -> tuple[float, list[str]]:
    """bench_build with the reader decoding every frame between targets (no NONREF skipping)."""
    codecs = video_module._SKIP_NONREF_CODECS
    video_module._SKIP_NONREF_CODECS = ()
    try:
        return bench_build(root, workers=0)
    finally:
        video_module._SKIP_NONREF_CODECS = codecs


def long_video(work: Path, minutes: float, width: int = 1920, height: int = 1080, gop: int = 30) -> tuple[Path, int]:
    """The EPIC-layout test video (written once into `work`, reused when its size matches)."""
    video = work / "EPIC-KITCHENS" / "P01" / "videos" / "P01_01.MP4"
    video.parent.mkdir(parents=True, exist_ok=True)
    num_frames = int(minutes * 60 * FPS)
    stamp = video.with_suffix(".gop")
    if video.exists() and stamp.exists() and stamp.read_text() == str(gop):
        with av.open(str(video)) as c:
            s = c.streams.video[0]
            if (s.frames, s.width, s.height) == (num_frames, width, height):
                return video, num_frames
    t0 = time.perf_counter()
    tmp = video.with_suffix(".tmp.MP4")
    write_video(tmp, num_frames, FPS, width, height, gop=gop)
    tmp.rename(video)
    stamp.write_text(str(gop))
    print(f"wrote {video} ({num_frames} frames, {width}x{height}, H.264 GOP {gop} with B-frames) "
          f"in {time.perf_counter() - t0:.1f} s")
    return video, num_frames


def small_sources(work: Path, clips: int) -> dict[str, dict]:
    """SS-v2 WebMs (VP9, 3.5 s, 427x240, 12 fps) and Bridge trajectories (38 JPEGs, 640x480)."""
    ssv2, bridge = work / "ssv2", work / "bridge" / "raw"
    labels = ssv2 / "train.json"
    if not labels.exists():
        for i in range(clips):
            write_video(ssv2 / "videos" / f"{1000 + i}.webm", 42, 12, 427, 240, codec="libvpx-vp9", hue=9 * i)
            write_bridge_traj(bridge / "env" / "2023-01-01_00-00-00" / "raw" / "traj_group0" / f"traj{i}", 38,
                              "open the drawer", hue=5 * i)
        labels.write_text(str([ssv2_entry(1000 + i, "pushing something", "Pushing [something]", ["cup"])
                               for i in range(clips)]).replace("'", '"'))
    return {"ssv2": {"kind": "ssv2", "annotations": str(labels), "media": str(ssv2 / "videos")},
            "bridge_v2": {"kind": "bridge_v2", "media": str(bridge)}}


def spread(values: list[float]) -> str:
    return f"median {statistics.median(values):.2f} (min {min(values):.2f}, max {max(values):.2f})"


def load() -> str:
    try:
        return "loadavg " + Path("/proc/loadavg").read_text().strip()
    except OSError:
        return "loadavg unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=2.0, help="length of the 59.94 fps video")
    parser.add_argument("--segments", type=int, default=20, help="EPIC narrations sampled (4 frames each)")
    parser.add_argument("--width", type=int, default=1920)
    parser.add_argument("--height", type=int, default=1080)
    parser.add_argument("--gop", type=int, default=30)
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds of every figure")
    parser.add_argument("--small-clips", type=int, default=16, help="SS-v2 / Bridge clips timed")
    parser.add_argument("--no-opencv", action="store_true", help="skip the OpenCV seek figure")
    parser.add_argument("--no-small", action="store_true", help="skip the SS-v2 / Bridge figures and the budget")
    parser.add_argument("--workdir", help="keep the videos here (default: a temp folder)")
    args = parser.parse_args()

    pinned = pin_threads()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="scr_ft_bench_"))
    video, num_frames = long_video(work, args.minutes, args.width, args.height, args.gop)
    clips = make_clips(num_frames, args.segments)
    per_clip = targets_for(clips, float(FPS))
    write_epic_csv(work / "ann.csv", [epic_row(f"P01_01_{i}", a, b, "open drawer") for i, (a, b) in enumerate(clips)])
    small = {} if args.no_small else small_sources(work, args.small_clips)
    targets = sum(map(len, per_clip))
    print(f"EPIC: {targets} frames from {args.segments} segments of a {args.minutes:g} min {args.width}x{args.height} "
          f"59.94 fps H.264 video (GOP {args.gop}, B-frames; one target per {num_frames / targets:.0f} frames); "
          f"1 thread, {pinned}; {args.rounds} interleaved rounds")
    print(f"load before: {load()}")

    figures: dict[str, list[float]] = {"scr-ft": [], "scr-ft-noskip": [], "decode-all": [], "keyframe-seek": []}
    if not args.no_opencv:
        figures["opencv-seek"] = []
    small_rates: dict[str, list[float]] = {"ssv2": [], "bridge_v2": []}
    bench_build(work, workers=0)  # untimed: the first build in a process pays one-time setup
    print(f"  every row's frame matches its pixels: {check_rows(work / 'out-local-0-epic_kitchens_100')} rows")
    hashes = set()
    # frames per CPU-second beside the wall-clock rate: on a loaded shared machine the CPU time a
    # single-threaded reader spends is the steadier figure
    cpu: dict[str, list[float]] = {name: [] for name in figures}

    def timed(name, fn, *fn_args):
        c0 = time.process_time()
        out = fn(*fn_args)
        cpu[name].append(targets / (time.process_time() - c0))
        return out

    for r in range(args.rounds):
        # the two builds alternate which goes first
        for name in ("scr-ft", "scr-ft-noskip") if r % 2 == 0 else ("scr-ft-noskip", "scr-ft"):
            rate, shas = timed(name, bench_build, work, 0) if name == "scr-ft" else timed(name, bench_build_noskip, work)
            figures[name].append(rate)
            hashes.add(tuple(shas))
        figures["decode-all"].append(timed("decode-all", bench_decode_all, video, per_clip))
        figures["keyframe-seek"].append(timed("keyframe-seek", bench_keyframe_seek, video, per_clip))
        if "opencv-seek" in figures:
            figures["opencv-seek"].append(timed("opencv-seek", bench_opencv_seek, video, per_clip))
        for kind, source in small.items():
            small_rates[kind].append(bench_build(work, workers=0, source=source)[0])
        print(f"  round {r + 1}: " + ", ".join(f"{k} {v[-1]:.2f}" for k, v in figures.items()) + " frames/s/core")
    print(f"load after: {load()}")

    print("frames/s/core (median, min-max over rounds):")
    for name, values in figures.items():
        print(f"  {name:14s} {statistics.median(values):8.2f}   ({min(values):.2f}-{max(values):.2f})")
    ratio = {name: [s / v for s, v in zip(figures["scr-ft"], values)] for name, values in figures.items()}
    print(f"ratio scr-ft / decode-all:    {spread(ratio['decode-all'])}   goal >= 5")
    print(f"ratio scr-ft / keyframe-seek: {spread(ratio['keyframe-seek'])}   goal >= 1.2")
    print(f"ratio scr-ft / scr-ft-noskip: {spread(ratio['scr-ft-noskip'])}")
    print("frames per CPU-second (median, min-max over rounds):")
    for name, values in cpu.items():
        print(f"  {name:14s} {statistics.median(values):8.2f}   ({min(values):.2f}-{max(values):.2f})")
    cpu_ratio = {name: [s / v for s, v in zip(cpu["scr-ft"], values)] for name, values in cpu.items()}
    for name in ("decode-all", "keyframe-seek", "scr-ft-noskip"):
        print(f"CPU-time ratio scr-ft / {name}: {spread(cpu_ratio[name])}")
    print(f"shards hash-equal with and without skipping, every round: {len(hashes) == 1} "
          f"({len(next(iter(hashes)))} shards)")
    assert len(hashes) == 1, "skipping non-reference frames changed the shards"
    if "opencv-seek" in figures:
        ocv = [k / o for k, o in zip(figures["keyframe-seek"], figures["opencv-seek"])]
        print(f"ratio scr-ft / opencv-seek:   {spread(ratio['opencv-seek'])}")
        print(f"ratio keyframe-seek (PyAV) / opencv-seek: {spread(ocv)}")

    if args.no_small:
        return
    # -- budget ---------------------------------------------------------------------------------
    epic_s = 1 / statistics.median(figures["scr-ft"])  # s per frame per core, 1080p
    ssv2_s = 4 / statistics.median(small_rates["ssv2"])  # s per clip (4 rows)
    bridge_s = 4 / statistics.median(small_rates["bridge_v2"])
    rows = [
        ("EPIC-KITCHENS-100", MIX["epic_kitchens_100"], 4 * MIX["epic_kitchens_100"], f"{epic_s * 1e3:.1f} ms/frame",
         4 * MIX["epic_kitchens_100"] * epic_s),
        ("Something-Something-v2", MIX["ssv2"], 4 * MIX["ssv2"], f"{ssv2_s * 1e3:.1f} ms/clip", MIX["ssv2"] * ssv2_s),
        ("BridgeData V2", MIX["bridge_v2"], 4 * MIX["bridge_v2"], f"{bridge_s * 1e3:.1f} ms/clip",
         MIX["bridge_v2"] * bridge_s),
    ]
    total = sum(r[4] for r in rows)
    print("\npaper mix budget (per-frame / per-clip costs above; 16 cores = 16 workers per node):")
    print("| source | clips | frames | cost/core (measured) | core-hours | 1 node, 16 cores |")
    print("|---|---:|---:|---|---:|---:|")
    for name, n, frames, cost, core_s in rows:
        print(f"| {name} | {n:,} | {frames:,} | {cost} | {core_s / 3600:.2f} | {core_s / 16 / 60:.1f} min |")
    print(f"| **total** | {sum(MIX.values()):,} | {4 * sum(MIX.values()):,} | | {total / 3600:.2f} | "
          f"**{total / 16 / 60:.1f} min** |")
    print(f"arithmetic: EPIC 4 x {MIX['epic_kitchens_100']:,} x {epic_s:.4f} s + SS-v2 {MIX['ssv2']:,} x {ssv2_s:.4f} s "
          f"+ Bridge {MIX['bridge_v2']:,} x {bridge_s:.4f} s = {total:,.0f} core-s; / 16 cores = "
          f"{total / 16 / 60:.1f} min per node; N nodes: {total / 16 / 60:.1f} / N min")


if __name__ == "__main__":
    main()
