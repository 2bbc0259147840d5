"""Settings read from the environment, each checked once with an error naming the variable.

    SCR_FT_CACHE_DIR       folder of the media and shard caches (default ~/.cache/scr-ft); it must
                           be a folder this process can write, or one it can create
    SCR_FT_CACHE_GB        GB of media the cache keeps (default 50; a finite number >= 0)
    SCR_FT_REMOTE_RETRIES  tries per remote read (default 4; an integer >= 1)
    SCR_FT_REMOTE_FETCHES  remote files one clip fetches at once (default 8; an integer >= 1)
    SCR_FT_REMOTE_TIMEOUT_S  seconds a remote request may wait for its connection or its next
                           bytes (default 30; a finite number > 0)

`scr-ft` checks them all at start-up (`check_environment`), before anything is read or written: a
bad value is one clear error, not a build in which every clip fails for an unrelated reason. An
unusable cache folder is an error too (not caching off): a build told where to cache that cannot
cache there would fetch every file again on every read, silently.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

CACHE_DIR_ENV = "SCR_FT_CACHE_DIR"
CACHE_GB_ENV = "SCR_FT_CACHE_GB"
RETRIES_ENV = "SCR_FT_REMOTE_RETRIES"
FETCHES_ENV = "SCR_FT_REMOTE_FETCHES"
TIMEOUT_ENV = "SCR_FT_REMOTE_TIMEOUT_S"
DEFAULT_CACHE_GB = 50.0
DEFAULT_RETRIES = 4
DEFAULT_FETCHES = 8
DEFAULT_TIMEOUT_S = 30.0


class SettingsError(ValueError):
    """An environment variable holds a value scr-ft cannot use; the message names it."""

    exit_code = 2


def _raw(name: str) -> str | None:
    value = os.environ.get(name)
    return value.strip() if value is not None and value.strip() else None


def _number(name: str, default: float, *, positive: bool) -> float:
    raw = _raw(name)
    if raw is None:
        return default
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value < 0 or (positive and value == 0):
        raise SettingsError(f"{name}={raw!r}: expected a finite number {'> 0' if positive else '>= 0'}")
    return value


def cache_gb() -> float:
    return _number(CACHE_GB_ENV, DEFAULT_CACHE_GB, positive=False)


def remote_timeout_s() -> float:
    return _number(TIMEOUT_ENV, DEFAULT_TIMEOUT_S, positive=True)


def _count(name: str, default: int, what: str) -> int:
    raw = _raw(name)
    if raw is None:
        return default
    try:
        value = int(raw)
    except ValueError:
        value = 0
    if value < 1:
        raise SettingsError(f"{name}={raw!r}: expected an integer >= 1 ({what})")
    return value


def remote_retries() -> int:
    return _count(RETRIES_ENV, DEFAULT_RETRIES, "tries per remote read")


def remote_fetches() -> int:
    return _count(FETCHES_ENV, DEFAULT_FETCHES, "remote files fetched at once")


def cache_dir() -> Path:
    raw = _raw(CACHE_DIR_ENV)
    return Path(raw).expanduser() if raw else Path.home() / ".cache" / "scr-ft"


def check_cache_dir(path: Path | None = None) -> Path:
    """The cache folder, created if needed and shown writable by writing a file there."""
    path = path or cache_dir()
    where = f"{CACHE_DIR_ENV}={str(path)!r}" if _raw(CACHE_DIR_ENV) else f"the cache folder {path}"
    if path.exists() and not path.is_dir():
        raise SettingsError(f"{where}: not a folder (set {CACHE_DIR_ENV} to a folder scr-ft may write)")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-check-"):
            pass
    except OSError as e:
        raise SettingsError(f"{where}: cannot write there ({e.strerror or e}); set {CACHE_DIR_ENV} to a folder "
                            "scr-ft may write") from e
    return path


def check_environment() -> None:
    """Every setting above, read and checked; raises SettingsError for the first bad one. The
    cache folder is checked (and created) here only when SCR_FT_CACHE_DIR names it: the default
    one is made on first use."""
    cache_gb()
    remote_retries()
    remote_fetches()
    remote_timeout_s()
    if _raw(CACHE_DIR_ENV):
        check_cache_dir()
