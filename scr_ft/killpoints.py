"""kill -9 a child process just before its N-th filesystem step: how crash safety is tested.

`bench/kill_sweep.py` (builds) and `tests/export/test_export_kills.py` (exports) both use it:

    hook = write_hook(tmp / "hook")                      # a sitecustomize.py in its own folder
    env = kill_env(hook, count_file=tmp / "n")           # count the steps of an uninterrupted run
    env = kill_env(hook, at=7)                           # SIGKILL just before the 7th

The child must import the checkout under test: `kill_env` puts the hook folder and this checkout
on PYTHONPATH. Counted steps are the calls of `os.replace/rename/unlink/rmdir` (what atomic writes,
renames and `shutil.rmtree` do); the count file holds the number made so far, rewritten at each.

Many runs of one `scr-ft` command (a kill at each of its steps) can share their imports instead
(torch and diffusers: ~8 s of CPU per fresh process here): `Forks` imports once, then runs each
command in a fork of itself, armed the same way (`arm`), so each run is still a process of its
own, killed like a fresh one.
"""

from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Self

REPO = Path(__file__).resolve().parents[1]
STEPS = ("replace", "rename", "unlink", "rmdir")

def arm(at: int | None = None, count_file: str | None = None, steps: tuple[str, ...] = STEPS) -> None:
    """In this process: count every call of `os.<step>` (writing the count so far to `count_file`)
    and SIGKILL this process just before the `at`-th."""
    import os
    import signal

    made = [0]

    def wrap(name):
        real = getattr(os, name)

        def op(*a, **k):
            made[0] += 1
            if count_file:
                with open(count_file, "w") as f:
                    f.write(str(made[0]))
            if made[0] == at:
                os.kill(os.getpid(), signal.SIGKILL)
            return real(*a, **k)

        setattr(os, name, op)

    for name in steps:
        if name:
            wrap(name)


# the sitecustomize.py of a fresh child: `arm` itself, armed from the environment kill_env sets
HOOK = f"import os\n\nSTEPS = {STEPS!r}\n\n\n" + inspect.getsource(arm) + """
if os.environ.get("SCR_FT_KILL_ARMED"):
    arm(int(os.environ.get("SCR_FT_KILL_AT", "0")) or None, os.environ.get("SCR_FT_KILL_COUNT"),
        tuple(os.environ.get("SCR_FT_KILL_STEPS", "").split(",")))
"""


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


# the process Forks starts: import the modules named, then fork once per request line
_ZYGOTE = """
import importlib, json, os, sys, traceback
for name in sys.argv[1:]:
    importlib.import_module(name)
from scr_ft.cli import main
from scr_ft.killpoints import arm
for line in sys.stdin:
    req = json.loads(line)
    pid = os.fork()
    if pid == 0:
        log = os.open(req["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(log, 1)
        os.dup2(log, 2)
        os.chdir(req["cwd"])
        arm(req["at"], req["count"], tuple(req["steps"]))
        try:
            code = main(req["args"])
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else 1
        except BaseException:
            traceback.print_exc()
            code = 1
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code or 0)
    _, status = os.waitpid(pid, 0)
    print(json.dumps(-os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)), flush=True)
"""


class Forks:
    """`scr-ft` commands run in forks of one process that imported `modules` first (see the module
    docstring). `run` returns (exit code, negative for a signal as subprocess gives it; the
    output). Use as a context manager; the environment is `env` (default: this process's)."""

    def __init__(self, modules: list[str], env: dict[str, str] | None = None):
        env = dict(os.environ if env is None else env)
        env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
        self.proc = subprocess.Popen([sys.executable, "-c", _ZYGOTE, *modules], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, env=env, cwd=REPO, text=True)

    def run(self, args: list, log: str | os.PathLike, at: int | None = None,
            count_file: str | os.PathLike | None = None, steps: tuple[str, ...] = STEPS,
            cwd: str | os.PathLike = REPO) -> tuple[int, str]:
        req = {"args": [str(a) for a in args], "at": at, "count": None if count_file is None else str(count_file),
               "steps": list(steps), "log": str(log), "cwd": str(cwd)}
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        answer = self.proc.stdout.readline()
        if not answer:
            raise RuntimeError(f"the forking process ended (exit code {self.proc.wait()})")
        return int(json.loads(answer)), Path(log).read_text(errors="replace")

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.proc.stdin.close()
        self.proc.wait(30)
