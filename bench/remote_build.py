"""Build time from s3:// against the same build from a local folder, with and without latency.

    python bench/remote_build.py                             # sample data x 4 copies, 3 rounds, --workers 2
    python bench/remote_build.py --copies 8 --rounds 5 --delay-ms 20 --workers 2

The sample data (EPIC-KITCHENS MP4s, SS-v2 WebMs, Bridge JPEG trajectories) is generated, copied
`--copies` times under distinct participant / trajectory names, and uploaded to an S3 API on
127.0.0.1 (moto's server mode, as the tests use, here in its own process). Each round builds three
times, interleaved so a change of machine load hits all three alike: from the local folder, from
s3:// on loopback, and from s3:// through a proxy that holds every request `--delay-ms` (what a
real bucket's 20-50 ms per request adds). Every s3:// build starts with an empty media cache, so
it includes every GET, and must give shards byte-identical to the local build. Printed: each
round, then the median and spread (min-max) of each time and ratio, with the load average
(`uptime`) before and after. Loopback S3 measures scr-ft's request overhead, not a network.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scr_ft import fs, settings
from scr_ft.config.recipe import parse_recipe
from scr_ft.pipeline.build import build_dataset
from scr_ft.sample_data import make_sample_data
from tests.conftest import demo_recipe_dict
from tests.remote_servers import DroppingProxy, free_port, upload


@contextlib.contextmanager
def s3_process():
    """moto's server in its own process: its request handling does not share this one's GIL."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(100):
            try:
                urllib.request.urlopen(url, timeout=1)
                break
            except OSError:
                time.sleep(0.1)
        yield url
    finally:
        proc.terminate()
        proc.wait()


def widen(root: Path, copies: int) -> None:
    """`copies` x the sample clips: EPIC participants copied under new ids (their rows too), Bridge
    trajectories copied under a new scene."""
    csv = root / "EPIC_100_train.csv"
    header, *rows = csv.read_text().splitlines()
    pids = sorted(p.name for p in (root / "EPIC-KITCHENS").iterdir())
    extra = []
    for k in range(1, copies):
        for pid in pids:
            new = root / "EPIC-KITCHENS" / f"{pid}c{k}"
            shutil.copytree(root / "EPIC-KITCHENS" / pid, new)
            for path in sorted(new.rglob("*"), key=lambda p: -len(p.parts)):  # deepest first
                if pid in path.name:
                    path.rename(path.with_name(path.name.replace(pid, f"{pid}c{k}")))
        for row in rows:
            for pid in pids:
                row = row.replace(f"{pid}_", f"{pid}c{k}_").replace(f",{pid},", f",{pid}c{k},")
            extra.append(row)
        bridge = root / "bridge" / "raw"
        shutil.copytree(bridge / "toykitchen1", bridge / f"toykitchen1c{k}")
    csv.write_text("\n".join([header, *rows, *extra]) + "\n")


def build(recipe: dict, out: Path, workers: int) -> tuple[float, dict]:
    t = time.perf_counter()
    summary = build_dataset(parse_recipe(recipe, "<bench>", Path("."), check_paths=False), str(out), workers=workers,
                            progress=False)
    return time.perf_counter() - t, summary


def load() -> str:
    return subprocess.run(["uptime"], check=False, capture_output=True, text=True).stdout.strip()


def spread(values: list[float], unit: str = "") -> str:
    return f"median {statistics.median(values):.2f}{unit} (min {min(values):.2f}, max {max(values):.2f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--copies", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2, help="build worker processes (0: inline)")
    ap.add_argument("--delay-ms", type=float, default=20.0, help="added to every request of the third build")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="scr_ft_remote_bench_"))
    data = work / "data"
    make_sample_data(data)
    widen(data, args.copies)
    os.environ.update(AWS_ACCESS_KEY_ID="bench", AWS_SECRET_ACCESS_KEY="bench", AWS_DEFAULT_REGION="us-east-1")
    local_recipe = demo_recipe_dict(data)
    s3_recipe = json.loads(json.dumps(local_recipe).replace(str(data), "s3://bench/data"))
    times: dict[str, list[float]] = {"local": [], "s3": [], "s3+delay": []}
    print(f"load before: {load()}")
    with s3_process() as endpoint:
        os.environ["AWS_ENDPOINT_URL"] = endpoint
        upload(data, "bench", "data")
        host, port = endpoint.removeprefix("http://").split(":")
        proxy = DroppingProxy((host, int(port)), delay_s=args.delay_ms / 1000)
        try:
            for r in range(args.rounds):
                t_local, s_local = build(local_recipe, work / f"local{r}", args.workers)
                line = [f"round {r}: {s_local['num_clips']} clips, {s_local['total_rows']} rows; local {t_local:.2f} s"]
                times["local"].append(t_local)
                for name, url in (("s3", endpoint), ("s3+delay", proxy.url)):
                    os.environ["AWS_ENDPOINT_URL"] = url
                    os.environ[settings.CACHE_DIR_ENV] = str(work / f"cache-{name}{r}")  # empty: every GET counted
                    fs.forget_filesystems()
                    t, _ = build(s3_recipe, work / f"{name}{r}", args.workers)
                    local_shards = sorted((work / f"local{r}/shards").iterdir())
                    same = [p.read_bytes() for p in local_shards] == \
                        [p.read_bytes() for p in sorted((work / f"{name}{r}/shards").iterdir())]
                    if not same:
                        raise SystemExit(f"round {r}: {name} shards differ from the local build's")
                    times[name].append(t)
                    line.append(f"{name} {t:.2f} s ({t / t_local:.2f}x)")
                print("; ".join(line) + "; shards identical", flush=True)
        finally:
            proxy.close()
    print(f"load after: {load()}")
    print(f"{args.rounds} rounds, --workers {args.workers}, --copies {args.copies}, delay {args.delay_ms:g} ms:")
    print(f"  local      {spread(times['local'], ' s')}")
    for name in ("s3", "s3+delay"):
        ratios = [t / t0 for t, t0 in zip(times[name], times["local"])]
        print(f"  {name:<10} {spread(times[name], ' s')}; s3/local ratio {spread(ratios, 'x')}")
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
