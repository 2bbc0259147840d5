"""Scripts run with the lerobot environment's python (scripts/setup_lerobot_env.sh), and how to run them.

`LEROBOT_PYTHON` is that interpreter (SCR_FT_LEROBOT_PYTHON points elsewhere); tests that need it
skip with `needs_lerobot_env` when it is missing.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
LEROBOT_PYTHON = Path(os.environ.get("SCR_FT_LEROBOT_PYTHON", REPO / ".venv-lerobot" / "bin" / "python"))
needs_lerobot_env = pytest.mark.skipif(
    not LEROBOT_PYTHON.exists(),
    reason=f"no lerobot environment at {LEROBOT_PYTHON}: bash scripts/setup_lerobot_env.sh (CI builds it)")


def lerobot_env() -> dict[str, str]:
    """The environment of a lerobot-env subprocess: this checkout's scr_ft first, nothing from the hub."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(REPO), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    env.pop("VIRTUAL_ENV", None)
    return env


def run_in_lerobot_env(args: list[str], timeout: int = 900) -> subprocess.CompletedProcess:
    """`LEROBOT_PYTHON args...` from the repository root; asserts it exits 0, showing its output if not."""
    proc = subprocess.run([str(LEROBOT_PYTHON), *map(str, args)], env=lerobot_env(), cwd=REPO,
                          capture_output=True, text=True, timeout=timeout, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    return proc
