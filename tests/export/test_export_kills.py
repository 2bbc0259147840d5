"""kill -9 of `scr-ft export --overwrite` before its N-th filesystem step (scr_ft/killpoints.py,
the hook bench/kill_sweep.py uses for builds), and two `scr-ft train` into one run folder.

The export contract: after a kill, OUT is absent or a complete export that verifies (the old one
or the new one, never a mix and never a folder without its checksums), and running the same
command again ends with the new export, verified, and no temporary folder beside it.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from scr_ft.checksums import verify_checksums
from scr_ft.killpoints import REPO, Forks, steps_made
from scr_ft.lock import HOST
from scr_ft.train.checkpoint import checkpoint_problems, list_checkpoints
from tests.conftest import cli


def _exported_step(out: Path) -> int | None:
    """The step of the export in `out` (None: absent), after checking it is complete."""
    if not out.exists():
        return None
    assert verify_checksums(out) == [], f"{out} looks like an export but does not verify"
    card = (out / "README.md").read_text()
    return 2 if "checkpoint-2 (step 2)" in card else 1 if "checkpoint-1 (step 1)" in card else -1


def _points(total: int, between: int = 6) -> list[int]:
    """The first four steps (start-up, the temporary folder, the two renames of --overwrite), the
    last three (deleting the set-aside export, releasing the lock) and every k-th between."""
    k = max(1, total // between)
    points = set(range(1, 5)) | set(range(1, total + 1, k)) | set(range(total - 2, total + 1))
    return sorted(n for n in points if 1 <= n <= total)


@pytest.mark.slow
def test_kill_at_filesystem_steps_of_an_overwriting_export(tmp_path, trained_run):
    from scr_ft.export import export_checkpoint

    old = tmp_path / "old"
    export_checkpoint(trained_run, old, checkpoint=1)
    # each run a process of its own, forked from one that imported torch and diffusers once
    forks = Forks(["scr_ft.cli", "scr_ft.export.export", "diffusers.models.unets.unet_2d_condition"],
                  env={**os.environ, "OMP_NUM_THREADS": "1"})

    def attempt(n: int | None, count: Path | None = None) -> tuple[Path, int, str]:
        parent = tmp_path / f"k{n}"
        out = parent / "model"
        parent.mkdir()
        shutil.copytree(old, out)
        code, output = forks.run(["export", trained_run, "--out", out, "--checkpoint", "2", "--overwrite"],
                                 log=tmp_path / f"k{n}.log", at=n, count_file=count)
        return out, code, output

    with forks:
        out, code, output = attempt(None, tmp_path / "count")
        assert code == 0, output
        total = steps_made(tmp_path / "count")
        assert _exported_step(out) == 2
        points = _points(total)
        assert len(points) >= 10, total
        killed = {n: attempt(n) for n in points}
    seen = set()
    for n, (out, code, output) in killed.items():
        assert code == -signal.SIGKILL, (n, code, output[-500:])
        step = _exported_step(out)
        assert step in (None, 1, 2), (n, step)
        seen.add(step)
        # the same command again finishes the job
        assert cli(["export", trained_run, "--out", out, "--checkpoint", "2", "--overwrite"]) == 0, n
        assert _exported_step(out) == 2, n
        assert sorted(p.name for p in out.parent.iterdir()) == ["model"], n  # no temp, lock or set-aside left
    print(f"export: {len(points)} of {total} filesystem steps killed; states seen after a kill: {seen}")
    assert {1, 2} <= seen  # kills landed both before and after the new export was in place


@pytest.mark.slow
def test_a_second_train_into_a_running_run_is_refused_and_the_first_finishes(tmp_path, trained_run, capsys):
    cfg = json.loads((trained_run / "run.json").read_text())["config"]
    run = tmp_path / "run"
    args = ["train", "--data", cfg["data"], "--pretrained", cfg["pretrained"], "--output-dir", str(run), "--cpu",
            "--gpus", "1", "--batch-size", "4", "--resolution", "64", "--num-workers", "0",
            "--checkpoint-every", "1", "--log-every", "1", "--report-to", "none", "--max-steps", "3",
            "--checkpoints-total-limit", "2"]
    log = tmp_path / "first.log"  # a file, not a pipe: a full pipe would stall the first run
    with log.open("w") as sink:
        first = subprocess.Popen([sys.executable, "-m", "scr_ft.cli", *args], cwd=REPO, stdout=sink, stderr=sink,
                                 env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        deadline = time.monotonic() + 300
        while not list_checkpoints(run):  # the first holds the lock and has saved checkpoint-1
            assert first.poll() is None and time.monotonic() < deadline, log.read_text()[-2000:]
            time.sleep(0.2)
        os.kill(first.pid, signal.SIGSTOP)  # held mid-run, lock and all, while the second tries
        try:
            assert cli(args) == 2
        finally:
            os.kill(first.pid, signal.SIGCONT)
        err = capsys.readouterr().err
        assert f"is being written by pid {first.pid} on {HOST}" in err
        assert first.wait(timeout=300) == 0, log.read_text()[-2000:]
    finally:
        if first.poll() is None:
            first.kill()
    found = list_checkpoints(run)
    assert [s for s, _ in found] == [2, 3] and all(not checkpoint_problems(p, hashes=True) for _, p in found)
    assert [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()] == [1, 2, 3]
