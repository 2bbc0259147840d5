"""build-dataset throughput per executor on one recipe: local 1 and 2 workers, Ray (2 CPUs).

    python bench/build_scaling.py                   # 2 min 456x256 H.264 video, 64 EPIC-like clips
    python bench/build_scaling.py --minutes 5 --clips 128

Prints frames/s for each and the ratios to one local worker, and checks the three runs wrote
identical shards (same sha256 list). Ray's cluster start-up is timed apart; each Ray task still
starts one worker process (the per-clip watchdog), which small shards do not amortise.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from build_dataset import bench_build, long_video, make_clips

from scr_ft.sample_data import epic_row, write_epic_csv


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=2.0)
    parser.add_argument("--clips", type=int, default=64)
    parser.add_argument("--clips-per-shard", type=int, default=16)
    parser.add_argument("--workdir", help="keep the video here (default: a temp folder)")
    args = parser.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="scr_ft_scaling_"))
    _, num_frames = long_video(work, args.minutes, 456, 256)
    clips = make_clips(num_frames, args.clips)
    write_epic_csv(work / "ann.csv", [epic_row(f"P01_01_{i}", a, b, "open drawer") for i, (a, b) in enumerate(clips)])
    results = {}
    for executor, workers in (("local", 1), ("local", 2)):
        results[(executor, workers)] = bench_build(work, workers, executor, args.clips_per_shard)
    import ray

    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)  # timed apart: a one-off cost
    startup = time.perf_counter() - t0
    results[("ray", 2)] = bench_build(work, 2, "ray", args.clips_per_shard)
    ray.shutdown()
    print(f"ray local cluster start-up: {startup:.1f} s (not in the figures below)")
    base = results[("local", 1)][0]
    for (executor, workers), (fps, _) in results.items():
        print(f"{executor:>5} x{workers}: {fps:7.1f} frames/s  ({fps / base:.2f}x local x1)")
    same = len({tuple(shas) for _, shas in results.values()}) == 1
    print(f"identical shards across executors: {same}")


if __name__ == "__main__":
    main()
