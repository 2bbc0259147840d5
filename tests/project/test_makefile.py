"""`make demo` / `make test`: the two commands from a fresh clone set up .venv first, once."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")
# two pytest-xdist workers, a file per worker at a time (tests/conftest.py splits the cores between them)
TEST_COMMAND = ".venv/bin/python -m pytest -n 2 --dist loadfile -q"


def _dry_run(folder: Path, target: str) -> list[str]:
    # under `make test` the suite runs inside make: a nested make would print "Entering directory"
    # and inherit a PYTEST_ARGS given on the outer command line
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MAKELEVEL", "MFLAGS", "PYTEST_ARGS",
                                                              "PYTEST_WORKERS")}
    out = subprocess.run(["make", "-n", "--no-print-directory", target], cwd=folder, env=env,
                         capture_output=True, text=True, check=True).stdout
    return out.splitlines()


def test_make_sets_up_once_then_runs_the_demo_or_the_tests(tmp_path):
    for rel in ("Makefile", "pyproject.toml", "scripts/setup.sh", "scripts/setup_probe.sh",
                "scripts/constraints.txt"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, tmp_path / rel)
    # a fresh clone: no .venv, so setup comes first
    assert _dry_run(tmp_path, "demo") == ["bash scripts/setup.sh", ".venv/bin/scr-ft demo --out demo"]
    assert _dry_run(tmp_path, "test") == ["bash scripts/setup.sh", TEST_COMMAND]
    stamp = tmp_path / ".venv" / ".scr-ft-setup-done"  # what setup.sh writes last
    stamp.parent.mkdir()
    stamp.touch()
    assert _dry_run(tmp_path, "test") == [TEST_COMMAND]
    later = stamp.stat().st_mtime + 10
    os.utime(tmp_path / "pyproject.toml", (later, later))  # a changed dependency list: set up again
    assert _dry_run(tmp_path, "demo")[0] == "bash scripts/setup.sh"
    assert "touch .venv/.scr-ft-setup-done" in (ROOT / "scripts" / "setup.sh").read_text()
    assert "make test" in (ROOT / ".ci" / "run").read_text().splitlines()
