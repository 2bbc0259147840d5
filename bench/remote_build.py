"""Build throughput from s3:// against the same build from a local folder.

    python bench/remote_build.py                 # sample data x 4 copies, one round
    python bench/remote_build.py --copies 8 --rounds 3

The sample data (EPIC-KITCHENS MP4s, SS-v2 WebMs, Bridge JPEG trajectories) is generated, copied
`--copies` times under distinct participant / trajectory names, and uploaded to an S3 API on
127.0.0.1 (moto's server mode, as the tests use, here in its own process). Both builds run inline (`--workers 0`), the
local one first, and must give byte-identical shards; the media cache starts empty, so the s3://
figure includes every ranged GET. Loopback S3 measures scr-ft's request overhead, not a network.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scr_ft import fs
from scr_ft.config.recipe import parse_recipe
from scr_ft.pipeline.build import build_dataset
from scr_ft.sample_data import make_sample_data
from tests.conftest import demo_recipe_dict
from tests.remote_servers import free_port, upload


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


def build(recipe: dict, out: Path) -> tuple[float, dict]:
    t = time.perf_counter()
    summary = build_dataset(parse_recipe(recipe, "<bench>", Path("."), check_paths=False), str(out), workers=0,
                            progress=False)
    return time.perf_counter() - t, summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--copies", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=1)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="scr_ft_remote_bench_"))
    data = work / "data"
    make_sample_data(data)
    widen(data, args.copies)
    os.environ.update(AWS_ACCESS_KEY_ID="bench", AWS_SECRET_ACCESS_KEY="bench", AWS_DEFAULT_REGION="us-east-1")
    local_recipe = demo_recipe_dict(data)
    s3_recipe = json.loads(json.dumps(local_recipe).replace(str(data), "s3://bench/data"))
    with s3_process() as endpoint:
        os.environ["AWS_ENDPOINT_URL"] = endpoint
        upload(data, "bench", "data")
        for r in range(args.rounds):
            os.environ[fs.CACHE_ENV] = str(work / f"cache{r}")
            fs.forget_filesystems()
            t_local, s_local = build(local_recipe, work / f"local{r}")
            t_s3, _ = build(s3_recipe, work / f"s3{r}")
            same = all((work / f"local{r}/shards" / p.name).read_bytes() == p.read_bytes()
                       for p in (work / f"s3{r}/shards").iterdir())
            clips = s_local["num_clips"]
            print(f"round {r}: {clips} clips, {s_local['total_rows']} rows; local {t_local:.2f} s "
                  f"({clips / t_local:.1f} clips/s), s3:// {t_s3:.2f} s ({clips / t_s3:.1f} clips/s); "
                  f"s3/local time ratio {t_s3 / t_local:.2f}; shards identical: {same}")
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
