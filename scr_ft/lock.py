"""One writer per folder, leftovers of dead writers, and child processes that die with their parent.

A writer (a build, a training run, an export) holds an advisory `flock` on `<folder>/.scr-ft.lock`
for its whole life; the file names the holder (pid, host, command, start time). The kernel drops
the lock when the holder dies, however it dies, so a lock left by a killed process is simply taken
over. Jobs that share one folder by design (the slices of a SLURM array build) hold it shared and
hold an exclusive lock of their own slice; a whole build or `merge-manifests` holds it exclusive.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from .fs import HOST, tmp_owner

log = logging.getLogger(__name__)

LOCK_FILE = ".scr-ft.lock"


class LockHeld(RuntimeError):
    """Another live process writes this folder."""

    exit_code = 2  # bad input (scr_ft.errors.EXIT_BAD_INPUT)


class FolderUnwritable(OSError):
    """The folder to lock is not a folder, or its lock file cannot be created (read-only, no permission)."""

    exit_code = 2  # bad input (scr_ft.errors.EXIT_BAD_INPUT)


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _describe(info: dict[str, Any]) -> str:
    if not info:
        return "another process (no holder recorded)"
    started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info.get("started_unix", 0)))
    return f"pid {info.get('pid')} on {info.get('host')} since {started} ({info.get('command', '?')})"


def _read_info(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return {}


class FolderLock:
    """Advisory lock on a folder; a context manager. `shared=True` for cooperating slice jobs.

    Raises (on enter):
        LockHeld: naming the live holder.
    """

    def __init__(self, folder: str | os.PathLike, what: str, shared: bool = False, name: str = LOCK_FILE,
                 wait: bool = False, remove_on_release: bool = False):
        self.folder = Path(folder)
        self.remove_on_release = remove_on_release  # for a lock beside the folder it guards (export)
        self.wait = wait  # block until free (only for short critical sections)
        self.path = self.folder / name
        self.what = what
        self.shared = shared
        self._fd: int | None = None

    def acquire(self) -> FolderLock:
        import fcntl

        if self.folder.exists() and not self.folder.is_dir():
            raise FolderUnwritable(f"{self.folder}: exists and is not a folder; {self.what} needs a folder there")
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:  # a read-only mount, no permission, a file where a parent folder should be
            raise FolderUnwritable(f"{e.filename or self.path}: {e.strerror or e}; {self.what} needs to write "
                                   f"{self.folder}") from e
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if self.shared else fcntl.LOCK_EX) | (0 if self.wait else fcntl.LOCK_NB))
        except OSError as e:
            os.close(fd)
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            holder = _describe(_read_info(self.path))
            raise LockHeld(f"{self.folder} is being written by {holder}; {self.what} needs it alone "
                           "(wait for it, stop it, or choose another folder)") from None
        if self._replaced(fd):  # unlinked by a releasing holder between our open and flock: retry
            os.close(fd)
            return self.acquire()
        previous = _read_info(self.path)
        if previous and previous.get("pid") != os.getpid() and not self.shared:
            log.info("%s: taking over the lock of %s, which is no longer running", self.folder, _describe(previous))
        self._fd = fd
        if not self.shared:  # a shared holder must not overwrite another shared holder's record
            info = {"pid": os.getpid(), "host": HOST, "command": " ".join(sys.argv[:3]) or self.what,
                    "what": self.what, "started_unix": round(time.time(), 3)}
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        return self

    def _replaced(self, fd: int) -> bool:
        try:
            return os.stat(self.path).st_ino != os.fstat(fd).st_ino
        except FileNotFoundError:
            return True

    def release(self) -> None:
        if self._fd is not None:
            if self.remove_on_release:
                self.path.unlink(missing_ok=True)  # still held: a newcomer opens a fresh file
            os.close(self._fd)  # closing drops the flock
            self._fd = None

    def __enter__(self) -> FolderLock:  # noqa: PYI034
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def remove_leftovers(folder: str | os.PathLike, all_dead: bool = False, prefix: str = "") -> list[Path]:
    """Delete temporary files/folders in `folder` whose writer is dead; returns what was removed.

    `all_dead`: the caller holds the folder's exclusive lock, so no other writer lives anywhere
    and every leftover is stale (also other hosts'). Otherwise only this host's dead pids count.
    """
    folder = Path(folder)
    removed = []
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        if prefix and not p.name.startswith(prefix):
            continue
        owner = tmp_owner(p.name)  # a name fs.tmp_name made, else None
        if owner is None:
            continue
        host, pid = owner
        mine = host in (None, HOST)
        if pid == os.getpid() and mine:
            continue
        if all_dead or (mine and not pid_alive(pid)):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed.append(p)
    if removed:
        log.info("removed %d leftover(s) of dead writers in %s", len(removed), folder)
    return removed


def die_with_parent(parent: int | None = None) -> None:
    """Make this (child) process end when its parent ends, even by kill -9.

    Linux: PR_SET_PDEATHSIG delivers SIGKILL the moment the parent thread dies. Elsewhere (macOS)
    a daemon thread polls the parent pid and exits when it changes (the orphan is re-parented).

    Args:
        parent: the pid that started this process, as the parent saw it. A child calls this only
            after its imports; if the parent died meanwhile, `os.getppid()` already names init,
            so without it that death would go unnoticed.
    """
    parent = os.getppid() if parent is None else parent
    if os.getppid() != parent:  # the parent is already gone
        os._exit(1)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            pr_set_pdeathsig = 1
            if libc.prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0) == 0:
                if os.getppid() != parent:  # the parent died before the call took effect
                    os._exit(1)
                return
        except (OSError, AttributeError):
            pass

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="scr-ft-parent-watch", daemon=True).start()
