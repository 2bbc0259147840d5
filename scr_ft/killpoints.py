"""kill -9 a child process just before its N-th filesystem step: how crash safety is tested.

`bench/kill_sweep.py` (builds) and `tests/export/test_export_kills.py` (exports) both use it:

    hook = write_hook(tmp / "hook")                      # a sitecustomize.py in its own folder
    env = kill_env(hook, count_file=tmp / "n")           # count the steps of an uninterrupted run
    env = kill_env(hook, at=7)                           # SIGKILL just before the 7th

The child must import the checkout under test: `kill_env` puts the hook folder and this checkout
on PYTHONPATH. Counted steps are the calls of `os.replace/rename/unlink/rmdir` (what atomic writes,
renames and `shutil.rmtree` do); the count file holds the number made so far, rewritten at each.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STEPS = ("replace", "rename", "unlink", "rmdir")

HOOK = '''
import os, signal
_at = int(os.environ.get("SCR_FT_KILL_AT", "0"))
_count_file = os.environ.get("SCR_FT_KILL_COUNT")
_n = [0]
def _wrap(name):
    real = getattr(os, name)
    def op(*a, **k):
        _n[0] += 1
        if _count_file:
            with open(_count_file, "w") as f:
                f.write(str(_n[0]))
        if _n[0] == _at:
            os.kill(os.getpid(), signal.SIGKILL)
        return real(*a, **k)
    setattr(os, name, op)
if os.environ.get("SCR_FT_KILL_ARMED"):
    for _name in os.environ.get("SCR_FT_KILL_STEPS", "").split(","):
        _wrap(_name)
'''


def write_hook(folder: str | os.PathLike) -> Path:
    """Write the sitecustomize.py into `folder` (created); returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "sitecustomize.py").write_text(HOOK)
    return folder


def kill_env(hook: str | os.PathLike, at: int | None = None, count_file: str | os.PathLike | None = None,
             steps: tuple[str, ...] = STEPS, base: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a child that counts its filesystem steps and dies by SIGKILL at the `at`-th."""
    env = {k: v for k, v in (os.environ if base is None else base).items()
           if k not in ("SCR_FT_KILL_AT", "SCR_FT_KILL_COUNT")}
    env.update(PYTHONPATH=os.pathsep.join([str(hook), str(REPO)]), SCR_FT_KILL_ARMED="1",
               SCR_FT_KILL_STEPS=",".join(steps))
    if at is not None:
        env["SCR_FT_KILL_AT"] = str(at)
    if count_file is not None:
        env["SCR_FT_KILL_COUNT"] = str(count_file)
    return env


def steps_made(count_file: str | os.PathLike) -> int:
    """How many steps the child counted (0 if it made none)."""
    path = Path(count_file)
    return int(path.read_text() or 0) if path.is_file() else 0
