"""kill -9 `scr-ft build-dataset` at every filesystem step, resume, and compare with a clean build.

    python bench/kill_sweep.py [--limit N]

The build runs inline (`--workers 0`), so every write happens in one process; a sitecustomize
on PYTHONPATH (scr_ft/killpoints.py) counts its renames/replaces/unlinks/rmdirs and SIGKILLs the
process just before the N-th. For each N the folder is then finished with `--resume` and must
hold exactly the shards (same sha256) of an uninterrupted build, pass `scr-ft inspect --verify`, and hold no
temporary file. Prints how many kill points recovered exactly.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # this checkout's scr_ft, also in-process (the children get it on PYTHONPATH)


def run(cmd, env=None):
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, check=False)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--limit", type=int, default=None, help="stop after this many kill points")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from scr_ft.killpoints import kill_env, steps_made, write_hook
    from scr_ft.manifest import Manifest
    from scr_ft.sample_data import make_sample_data

    tmp = Path(tempfile.mkdtemp(prefix="scr-ft-kill-"))
    try:
        data = tmp / "data"
        make_sample_data(data)
        recipe = tmp / "r.yaml"
        recipe.write_text(yaml.safe_dump({"name": "sweep", "seed": 0, "clips_per_shard": 2, "sources": [
            {"kind": "epic_kitchens_100", "annotations": str(data / "EPIC_100_train.csv"),
             "media": str(data / "EPIC-KITCHENS"), "max_clips": 4},
            {"kind": "bridge_v2", "media": str(data / "bridge" / "raw")}]}))
        hook = write_hook(tmp / "hook")
        build = [sys.executable, "-m", "scr_ft.cli", "build-dataset", str(recipe), "--workers", "0", "--quiet"]
        ref = tmp / "ref"
        assert run(build + ["--out", str(ref)]).returncode == 0
        want = [s["sha256"] for s in Manifest(ref).summary["shards"]]
        count = tmp / "count"
        assert run(build + ["--out", str(tmp / "count_run")], kill_env(hook, count_file=count)).returncode == 0
        total = steps_made(count)
        points = list(range(1, total + 1))[: args.limit]
        ok, bad = 0, []
        t0 = time.perf_counter()
        for n in points:
            out = tmp / f"k{n}"
            killed = run(build + ["--out", str(out)], kill_env(hook, at=n))
            if killed.returncode != -9:
                bad.append((n, f"not killed (exit {killed.returncode})"))
                continue
            resumed = run(build + ["--out", str(out), "--resume"])
            if resumed.returncode != 0:
                bad.append((n, f"--resume exit {resumed.returncode}: {resumed.stderr.strip().splitlines()[-1:]}"))
                continue
            got = [s["sha256"] for s in Manifest(out).summary["shards"]]
            verify = run([sys.executable, "-m", "scr_ft.cli", "inspect", str(out), "--verify", "--samples", "2"])
            leftovers = [p.name for p in out.rglob(".*") if ".tmp-" in p.name]
            if got != want or verify.returncode != 0 or leftovers:
                bad.append((n, f"shards equal {got == want}, verify exit {verify.returncode}, leftovers {leftovers}"))
                continue
            ok += 1
            shutil.rmtree(out)
        load = os.getloadavg()
        print(json.dumps({"kill_points": len(points), "filesystem_steps_in_a_build": total,
                          "recovered_exactly": ok, "failures": bad,
                          "seconds": round(time.perf_counter() - t0, 1),
                          "load_avg_1_5_15": [round(x, 2) for x in load]}, indent=2))
        return 0 if not bad else 1
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
