"""The one filesystem layer: every stage reads and writes through it, wherever the data lives.

A location is a local path, `file://...`, or a URL fsspec knows (`s3://`, `gs://`, `http(s)://`,
`memory://`...; `pip install 'scr-ft[remote]'` brings s3fs, gcsfs and aiohttp). What it owns:

- **one client per protocol** (`filesystem`): fsspec reads credentials and endpoints from each
  backend's standard environment and config files (`AWS_ACCESS_KEY_ID`, `AWS_ENDPOINT_URL`,
  `AWS_PROFILE`, ~/.aws/, `GOOGLE_APPLICATION_CREDENTIALS`...), never from a recipe;
  `forget_filesystems()` drops it so the next call sees a changed environment. Local paths
  (and `file://`) use plain `open`/`os` calls.
- **the one "stays inside its root" rule** (`inside`): a path read from data never leads out of
  the folder it was read from.
- **the one temporary-name scheme** (`tmp_name`, read back by `tmp_owner`): `.NAME.ROLE-HOST-PID`,
  so `lock.remove_leftovers` can tell a dead writer's file from a live one's.
- **atomic writes** (`write_bytes_atomic` and its JSON / Parquet forms): local files go to a
  temporary sibling, are fsynced and renamed; on an object store one PUT is the commit (a reader
  sees the old object or the new one, never half). A folder counts as complete only once the file
  written last exists (a manifest's manifest.json, a checkpoint's COMPLETE.json): data first, that
  file last.
- **retried, ranged reads** (`RangeFile`): each buffer fill is one ranged GET, retried on a
  dropped connection; a short answer is an error, never a silently short file. PyAV and the MCAP
  reader fetch only the parts they seek to.
- **the media cache** (`MediaCache`): a file opened a second time (an EPIC video shared by many
  narrations, a frame tar, a re-read after a filter rejected frames) is downloaded once into a
  local, size-bounded read-through cache kept between runs.
- **concurrent fetches** (`read_many`): the small files one clip needs (a Bridge trajectory's
  JPEGs) are fetched together, a bounded number at a time, instead of one round trip each.
- **sealed folders** (`seal`, `sealed_problems`): a listing of every file with its size and
  sha256, written last, and the check of a folder against it (checkpoints, exports).

`Folder` is a rooted view of one location (datatrove's DataFolder is the model): the manifest
writer and reader, the build and the dedup pass address files relative to it.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import posixpath
import re
import socket
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from functools import lru_cache
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from .settings import cache_dir, cache_gb, remote_fetches, remote_retries, remote_timeout_s

HOST = socket.gethostname()  # in temporary names: whose file it is
RANGE_BYTES = 4 << 20  # one ranged GET per 4 MiB buffer fill
# read_bytes(check=...): the bytes a header check sees first. Frames are mostly smaller (one GET);
# a JPEG's size sits after its APPn segments, each up to 64 KiB
HEAD_BYTES = 256 << 10
AHEAD_BYTES = 64 << 20  # fetch_ahead: what one shard's files may hold in memory


class RemoteReadError(Exception):
    """A remote read failed after its retries, or came back shorter than the file says it is.

    Not an OSError on purpose: the readers' handlers for damaged files (which map OSError to
    `missing_media`, `unreadable_video`...) let it through, so the clip is recorded as
    `remote_read`, a failure `--resume` retries, not as bad data."""


class RemoteChanged(RemoteReadError):
    """A remote object is not the version this process first saw (its ETag / generation /
    Last-Modified and size moved): reading on would mix two versions of one file. Recorded as
    `remote_changed`."""


class PathEscape(ValueError):
    """A path read from data leads outside the folder it belongs to."""


def _decodings(rel: str) -> list[str]:
    """`rel` and what a server may make of it: percent-escapes undone (repeatedly: `%252e` is
    `%2e` after one decoding, `.` after two)."""
    from urllib.parse import unquote

    forms = [rel]
    while (nxt := unquote(forms[-1])) != forms[-1] and len(forms) < 4:
        forms.append(nxt)
    return forms


# --- locations ---------------------------------------------------------------------------------

def is_remote(path: str | os.PathLike) -> bool:
    """True for URLs other than file:// (those are read as local paths)."""
    text = str(path)
    return "://" in text and not text.startswith("file://")


def local_path(path: str | os.PathLike) -> str:
    """`file:///x` -> `/x`; anything else unchanged."""
    return str(path).removeprefix("file://")


def join(root: str, rel: str) -> str:
    return f"{root.rstrip('/')}/{rel}" if is_remote(root) else os.path.join(local_path(root), rel)


def inside(root: str | os.PathLike, rel: str, real: bool = False) -> str:
    """`root/rel` for a path taken from data (an annotation, a listing, manifest.json), refusing one
    that leads outside `root`: the one rule every reader and writer applies.

    Refused (PathEscape): an absolute `rel`, a URL, a NUL byte; remote roots: `..` that climbs out
    (lexically: an object store has no links; backslashes refused too), and the result is
    normalised (`a/../b` -> `b`); local roots: a target whose real path (`..` and every symlink
    resolved) is outside the real root (a root reached through a link is fine; links that stay
    inside are followed). `real`: return that resolved path instead of the plain join.
    Raises OSError / RuntimeError on a symlink loop (nothing there can be read).
    """
    root = str(root)
    if "\0" in rel:
        raise PathEscape(f"path {rel!r} holds a NUL byte")
    if "://" in rel or rel.startswith("/") or os.path.isabs(rel):
        raise PathEscape(f"path {rel!r} must be relative to {root}")
    if is_remote(root):
        # a URL is decoded again by the server (and a store's client may read `?`/`#` as a query
        # or a version): the rule holds for every form the path can take on the way
        for form in _decodings(rel):
            norm = posixpath.normpath(form) if form else "."
            if any(c in form for c in "\\\0?#") or form.startswith("/") or "://" in form \
                    or norm == ".." or norm.startswith("../"):
                raise PathEscape(f"path {rel!r} escapes its root {root} (as {form!r})" if form != rel else
                                 f"path {rel!r} escapes its root {root}")
        norm = posixpath.normpath(rel) if rel else "."
        return root.rstrip("/") if norm == "." else join(root, norm)
    base = local_path(root)
    real_root = Path(base).resolve()
    target = (real_root / rel).resolve()  # RuntimeError / OSError on a symlink loop
    if target != real_root and real_root not in target.parents:
        raise PathEscape(f"path {rel!r} escapes its root {real_root}")
    return str(target) if real else os.path.join(base, rel)


# --- temporary names ---------------------------------------------------------------------------

_TMP = re.compile(r"^\..+\.(?P<role>tmp|export|old)-(?:(?P<host>.+)-)?(?P<pid>\d+)(?:\.tmp|\.[a-z0-9]{1,5})?$")


def tmp_name(name: str, role: str = "tmp", suffix: str = "") -> str:
    """The temporary sibling name of `name` while this process writes it: `.NAME.ROLE-HOST-PID`.
    `role`: "tmp" (a file being written), "export" / "old" (an export folder being written / set
    aside). Host and pid say whose it is (see `tmp_owner`, lock.remove_leftovers). `suffix` (".mp4")
    ends the name, for writers that choose the format by it (a video encoder)."""
    return f".{name}.{role}-{HOST}-{os.getpid()}{suffix}"


def tmp_owner(name: str) -> tuple[str | None, int] | None:
    """(host, pid) of a name `tmp_name` made, else None. Names of older versions (no host:
    `.NAME.tmp-PID`, `.NAME.export-PID.tmp`) give host None (this host)."""
    m = _TMP.match(name)
    return (m.group("host"), int(m.group("pid"))) if m else None


# --- the client --------------------------------------------------------------------------------

@lru_cache(maxsize=16)
def _client(protocol: str):
    try:
        import fsspec
    except ImportError as e:  # fsspec comes with the remote extra (and with datasets)
        raise ImportError(f"{protocol}:// paths need fsspec and its backend: pip install 'scr-ft[remote]'") from e
    # one instance per protocol; fsspec reads the standard environment for credentials. Every
    # request has a bound (SCR_FT_REMOTE_TIMEOUT_S to connect and between bytes, 4 x that in all),
    # and the backends' own retries are off: _retry is the one retry loop, so its count holds
    t = remote_timeout_s()
    options: dict[str, Any] = {}
    if protocol in ("http", "https"):
        import aiohttp

        options["client_kwargs"] = {"timeout": aiohttp.ClientTimeout(total=4 * t, connect=t, sock_connect=t,
                                                                     sock_read=t)}
    elif protocol in ("s3", "s3a"):
        options["config_kwargs"] = {"connect_timeout": t, "read_timeout": t,
                                    "retries": {"max_attempts": 1, "mode": "standard"}}
        # s3fs splits a whole-file read of a large object into parallel ranges, so it asks every
        # object's size first: two round trips per small file. Large files go through RangeFile anyway.
        options["max_concurrency"] = 1
    elif protocol in ("gs", "gcs"):
        options["requests_timeout"] = 4 * t
    fs = fsspec.filesystem(protocol, **options)
    if protocol in ("s3", "s3a"):
        fs.retries = 1  # s3fs's own loop around throttling answers (a class setting, not an argument)
    return fs


def filesystem(url: str):
    """(fsspec filesystem, path inside it) of a remote URL; the one place a client is made."""
    protocol = url.split("://", 1)[0]
    fs = _client(protocol)
    return fs, (url if protocol in ("http", "https") else fs._strip_protocol(url))


def forget_filesystems() -> None:
    """Drop the filesystem instances made so far, so the next call sees a changed environment
    (another AWS_ENDPOINT_URL or credentials)."""
    _client.cache_clear()
    with contextlib.suppress(ImportError):
        import fsspec

        for cls in fsspec.registry.values():  # the implementations imported so far
            cls.clear_instance_cache()


_DEADLINE: list[float] = []  # monotonic time by which the current clip's reads must end (see deadline)


@contextlib.contextmanager
def deadline(seconds: float | None) -> Iterator[None]:
    """Remote reads inside give up (RemoteReadError) once `seconds` have passed: the bound of
    one clip when it is read in this process (`--workers 0`), where no watchdog can kill it."""
    _DEADLINE.append(time.monotonic() + seconds if seconds else float("inf"))
    try:
        yield
    finally:
        _DEADLINE.pop()


def _left(fs) -> dict[str, float]:
    """`timeout=` for one call of an async fsspec client (fsspec's sync wrapper takes it, cancelling
    the request): what is left of the clip's deadline, so one stalled request cannot outlast it."""
    if not _DEADLINE or _DEADLINE[-1] == float("inf") or not getattr(fs, "async_impl", False):
        return {}
    return {"timeout": max(1.0, _DEADLINE[-1] - time.monotonic())}


def status_of(e: BaseException) -> int | None:
    """The HTTP status behind a backend's exception (aiohttp's, botocore's), if it says one."""
    seen = 0
    while e is not None and seen < 8:
        status = getattr(e, "status", None) or getattr(e, "code", None)
        if isinstance(status, int) and 100 <= status < 600:
            return status
        meta = (getattr(e, "response", None) or {}) if isinstance(getattr(e, "response", None), dict) else {}
        code = meta.get("ResponseMetadata", {}).get("HTTPStatusCode")
        if isinstance(code, int):
            return code
        e, seen = e.__cause__ or e.__context__, seen + 1
    return None


def _definitely_missing(e: BaseException) -> bool:
    """A FileNotFoundError that means the object is not there (a 404 / NoSuchKey, or a local
    miss), not one a backend made of a failed request (fsspec's http client turns any failed
    HEAD and GET into FileNotFoundError)."""
    status = status_of(e)
    return status is None or status in (404, 410)


def _retry(call: Callable[[], Any], url: str, where: str = "", tries: int | None = None):
    """`call()`, tried again (with backoff) on any error but a missing or forbidden file. A 5xx,
    429 / SlowDown, timeout or dropped connection is transient: after the last try it is a
    RemoteReadError (`remote_read`, which --resume retries); only a definite 404 is missing."""
    tries = max(1, int(tries or remote_retries()))
    if _FAILED is not None and url in _FAILED:  # the store already failed this file in this shard
        raise RemoteReadError(f"{url}{where}: not asked again in this shard, it failed before ({_FAILED[url]})")
    try:
        return _tries(call, url, where, tries)
    except RemoteChanged:
        raise
    except RemoteReadError as e:
        if _FAILED is not None:
            _FAILED[url] = str(e)[:300]
        raise


def _tries(call: Callable[[], Any], url: str, where: str, tries: int):
    problem = ""
    for attempt in range(tries):
        if attempt:
            time.sleep(min(2.0, 0.1 * 2 ** attempt))
        if _DEADLINE and time.monotonic() > _DEADLINE[-1]:
            raise RemoteReadError(f"{url}{where}: the clip's time limit passed ({problem or 'waiting'})")
        try:
            return call()
        except FileNotFoundError as e:
            if _definitely_missing(e):
                raise
            problem = f"{type(e.__cause__ or e).__name__} {status_of(e)}: {e.__cause__ or e}"
        except (PermissionError, IsADirectoryError, RemoteChanged):
            raise
        except Exception as e:  # backends raise their own types (aiohttp, botocore)
            if status_of(e) in (404, 410):
                raise FileNotFoundError(f"{url}: no such file") from e
            if status_of(e) in (401, 403):
                raise PermissionError(f"{url}: access denied ({e})") from e
            if status_of(e) == 412:
                raise RemoteChanged(f"{url}{where}: the object changed since it was first read ({e})") from e
            problem = f"{type(e).__name__}: {e}"
    raise RemoteReadError(f"{url}{where}: {problem} (after {tries} tries)")


# --- reading -----------------------------------------------------------------------------------

_REMEMBERED: dict[str, dict | None] | None = None  # info per remote path, inside `remembering()`
_FAILED: dict[str, str] | None = None  # url -> why the store failed it, inside `remembering()`
_LISTED: set[str] | None = None  # remote folders whose listing answers for every name under them


@contextlib.contextmanager
def remembering() -> Iterator[None]:
    """Inside, each remote file's info (size, ETag, whether it exists) is asked of the store once,
    and a folder listing answers for the files it lists: a shard's clips look up one video or
    trajectory several times (is it there, how big, open it, probe it), each lookup a round trip.
    For the span of one shard or one plan, whose inputs do not change under it; nested uses share
    the outer one. A file the store failed to serve (after its retries, or past a clip's deadline)
    is not asked for again inside: the shard's other clips of a stalled video fail at once as
    remote_read (which --resume retries) instead of each waiting out its own deadline."""
    global _REMEMBERED, _FAILED, _LISTED
    if _REMEMBERED is not None:
        yield
        return
    _REMEMBERED, _FAILED, _LISTED = {}, {}, set()
    try:
        yield
    finally:
        _REMEMBERED, _FAILED, _LISTED = None, None, None


_PINS: list[dict[str, tuple]] = []  # url -> the version first seen, while `pinning` is on (a build)


def pinning_on() -> bool:
    return bool(_PINS)


@contextlib.contextmanager
def pinning(versions: dict[str, tuple] | None = None) -> Iterator[dict[str, tuple]]:
    """While inside, every remote object keeps the version `info` first saw (url -> (size, tag),
    in `versions`, which a caller may keep across calls: one build, one worker); a later answer
    with another version raises RemoteChanged."""
    _PINS.append({} if versions is None else versions)
    try:
        yield _PINS[-1]
    finally:
        _PINS.pop()


def version_of(found: dict) -> tuple:
    """What identifies one version of an object: its size with its ETag, else its generation
    (gcs), else its modification time."""
    tag = (found.get("ETag") or found.get("etag") or found.get("generation") or found.get("VersionId")
           or found.get("LastModified") or found.get("last_modified") or found.get("mtime") or found.get("updated"))
    return (int(found.get("size") or 0), str(tag) if tag is not None else None)


def info(path: str) -> dict | None:
    """A remote file's fsspec info (size, ETag...), or None when it definitely does not exist
    (404 / NoSuchKey). A store that fails (5xx, 429, a timeout) is retried and then raises
    RemoteReadError, never a missing file. Inside `pinning`, the first version seen of each file
    is kept: a later answer with another version raises RemoteChanged (the plan was made from the
    first)."""
    memo = _REMEMBERED
    if memo is not None and path in memo:
        found = memo[path]
    elif _LISTED and posixpath.dirname(path) in _LISTED:  # listed with its folder, and not there
        found = None
    else:
        found = _ask_info(path)
        if memo is not None:
            memo[path] = found
    if found is not None:  # a remembered answer is pinned and recorded like a fresh one
        _pin(path, found)
    return found


def _ask_info(path: str, tries: int | None = None) -> dict | None:
    fs, p = filesystem(path)

    def ask() -> dict:
        try:
            return fs.info(p, **_left(fs))
        except OSError as e:
            if isinstance(e, FileNotFoundError) or status_of(e) is None:
                raise
            raise RemoteReadError(f"{type(e).__name__}: {e}") from e

    try:
        return _retry(ask, path, ": info", tries)
    except FileNotFoundError:
        return None


_SEEN: list[dict[str, tuple]] = []  # url -> version of each remote file looked up, inside `recording`


@contextlib.contextmanager
def recording() -> Iterator[dict[str, tuple]]:
    """Inside, the version (see version_of) of every remote file whose info is asked: what a shard
    was built from, recorded in its stats so that --resume can tell when the data moved."""
    _SEEN.append({})
    try:
        yield _SEEN[-1]
    finally:
        _SEEN.pop()


def _pin(path: str, found: dict) -> None:
    if found.get("type") != "file":
        return
    version = version_of(found)
    for seen in _SEEN:
        seen.setdefault(path, version)
    if _PINS:
        first = _PINS[-1].setdefault(path, version)
        if first != version:
            raise RemoteChanged(f"{path}: changed while this build read it (was {first}, now {version})")


def is_file(path: str) -> bool:
    if not is_remote(path):
        return os.path.isfile(local_path(path))
    found = info(path)
    return found is not None and found.get("type") == "file"


def is_dir(path: str) -> bool:
    if not is_remote(path):
        return os.path.isdir(local_path(path))
    if _LISTED and posixpath.dirname(path) in _LISTED:
        return (_REMEMBERED.get(path) or {}).get("type") == "directory"
    fs, p = filesystem(path)
    try:
        return bool(_retry(lambda: fs.isdir(p, **_left(fs)), path, ": is it a folder"))
    except FileNotFoundError:
        return False


def exists(path: str) -> bool:
    if not is_remote(path):
        return os.path.exists(local_path(path))
    return is_file(path) or is_dir(path)


def _entries(path: str) -> list[tuple[str, bool]]:
    """(name, is_dir) of what is directly under the remote folder `path`, sorted by name."""
    fs, p = filesystem(path)
    folder_only = getattr(fs, "_lsdir", None)  # s3fs: its ls of an empty prefix lists the parent too, to tell a file

    def ask() -> list[dict]:
        if folder_only is None:
            return fs.ls(p, detail=True, **_left(fs))
        from fsspec.asyn import sync

        return sync(fs.loop, folder_only, p, **_left(fs))

    try:  # a listing that fails is an error (RemoteReadError), never a smaller dataset
        infos = _retry(ask, path, ": listing")
    except FileNotFoundError:
        return []
    return _named(path, p, infos)


def _named(path: str, p: str, infos: Iterable[dict]) -> list[tuple[str, bool]]:
    """(name, is_dir) of the entries directly under `path` (`p` inside its filesystem), sorted,
    each one's info remembered: a listed file or folder needs no lookup of its own."""
    out, memo = {}, _REMEMBERED
    for entry in infos:
        name = entry["name"].rstrip("/").rsplit("/", 1)[-1]
        if name and entry["name"].rstrip("/") != p.rstrip("/"):
            out[name] = entry.get("type") == "directory"
            if memo is not None and (out[name] or "size" in entry):
                memo.setdefault(join(path, name), entry)
    return sorted(out.items())


def _tree(path: str) -> dict[str, list[tuple[str, bool]]]:
    """Every folder of the remote tree under `path` (itself included) -> its (name, is_dir)
    entries, from one flat listing of the tree (an object store pages through its keys: one
    request per 1000 of them, instead of one per folder)."""
    fs, p = filesystem(path)
    p = p.rstrip("/")
    try:
        found = _retry(lambda: fs.find(p, detail=True, withdirs=True, **_left(fs)), path, ": listing")
    except FileNotFoundError:
        found = {}
    under: dict[str, list[dict]] = {p: []}

    def folder(name: str) -> None:  # known from its own entry or only from the keys below it
        if name not in under:
            under[name] = []
            parent = name.rsplit("/", 1)[0]
            folder(parent)
            under[parent].append({"name": name, "type": "directory", "size": 0})

    for name, entry in found.items():
        name = name.rstrip("/")
        if name.startswith(p + "/"):
            if entry.get("type") == "directory":
                folder(name)
            else:
                parent = name.rsplit("/", 1)[0]
                folder(parent)
                under[parent].append(entry)
    url = path.rstrip("/")
    return {url + name[len(p):]: _named(url + name[len(p):], name, infos) for name, infos in under.items()}


def listed(*folders: str) -> None:
    """Inside `remembering`, list each remote folder once (several together, at most
    SCR_FT_REMOTE_FETCHES at a time), so that its listing answers every later lookup of a name
    directly under it, there or not (`info`, `is_file`, `is_dir`): one LIST for a folder of
    candidates instead of a HEAD each (and, on s3, a second LIST for each one missing). Local
    folders, http(s) (whose index pages need not list everything) and calls outside `remembering`
    do nothing."""
    if _LISTED is None:
        return
    todo = sorted({f.rstrip("/") for f in folders if lists_every_name(f)} - _LISTED)
    if todo:
        with ThreadPoolExecutor(min(len(todo), remote_fetches()), thread_name_prefix="scr-ft-list") as pool:
            list(pool.map(_entries, todo))
    _LISTED.update(todo)


def lists_every_name(url: str) -> bool:
    """A listing of this remote folder names everything in it (an object store's does; an http
    index page need not, and a local folder is not listed this way)."""
    return is_remote(url) and not url.startswith(("http://", "https://"))


def remember(path: str, found: dict) -> None:
    """Inside `remembering`, take `found` (the info of a listing made elsewhere: the build's plan)
    as the store's answer for `path`: no lookup of its own, and that version pinned like any other."""
    if _REMEMBERED is not None:
        _REMEMBERED.setdefault(path, found)


def listdir(path: str) -> list[str]:
    if not is_remote(path):
        return os.listdir(local_path(path))
    return [name for name, _ in _entries(path)]


Keep = Callable[[str, list[str], list[str]], list[str]]  # (folder, dirnames, filenames) -> the dirnames to enter


def walk(root: str, keep: Keep | None = None, whole: Callable[[str], bool] | None = None
         ) -> Iterator[tuple[str, list[str], list[str]]]:
    """os.walk for a remote folder: top-down, sorted. The folders are listed concurrently (at most
    SCR_FT_REMOTE_FETCHES at a time), each as soon as its parent's listing is in: one round trip per
    level of the tree, not one per folder. `keep(folder, dirnames, filenames)` names the folders to
    enter, so that the others are never listed; a caller may still prune `dirnames` in place (what
    it drops is not yielded, though it may have been listed). `whole(folder)`: list that folder's
    tree in one flat listing (see _tree) instead of folder by folder, for trees small enough that
    listing what `keep` would skip costs less than a round trip per level (in an object store;
    elsewhere folder by folder)."""
    pool = ThreadPoolExecutor(remote_fetches(), thread_name_prefix="scr-ft-list")
    flat = whole if whole is not None and lists_every_name(root) else None

    def crawl(path: str, tree: dict[str, list[tuple[str, bool]]] | None = None
              ) -> tuple[str, list[str], list[str], dict[str, Future]]:
        if tree is None and flat is not None and flat(path):
            tree = _tree(path)
        entries = _entries(path) if tree is None else tree.get(path, [])
        dirnames = [n for n, d in entries if d]
        filenames = [n for n, d in entries if not d]
        enter = dirnames if keep is None else keep(path, list(dirnames), list(filenames))
        if tree is None:
            return path, dirnames, filenames, {name: pool.submit(crawl, join(path, name)) for name in enter}
        below = {}
        for name in enter:  # listed already: walked here, no request
            below[name] = Future()
            below[name].set_result(crawl(join(path, name), tree))
        return path, dirnames, filenames, below

    def emit(listing: Future) -> Iterator[tuple[str, list[str], list[str]]]:
        path, dirnames, filenames, below = listing.result()  # a failed listing raises here, in walk order
        yield path, dirnames, filenames
        for name in dirnames:
            if name in below:
                yield from emit(below[name])

    try:
        yield from emit(pool.submit(crawl, root))
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def read_bytes(path: str, check: Callable[[bytes], None] | None = None) -> bytes:
    """A whole file. Remote: one GET (no size lookup first: annotations and JPEG frames are small
    and read once), retried like a ranged read; the HTTP client refuses a body shorter than its
    Content-Length, so a cut connection is an error here too, never a short file.

    `check(head)` (a size bound: a JPEG header claiming 30000 x 30000) sees the first HEAD_BYTES
    before the rest is fetched, and raises to refuse the file. Remote: the first GET asks for
    those bytes only; a file longer than that is then fetched whole in a second GET (one version
    of it, never a head of one and a tail of another)."""
    if not is_remote(path):
        with open(local_path(path), "rb") as f:
            if check is None:
                return f.read()
            check(head := f.read(HEAD_BYTES))
            return head + f.read()
    if _HELD and path in _HELD:
        data = _HELD[path]
        if check is not None:
            check(data[:HEAD_BYTES])
        return data
    fs, p = filesystem(path)
    if check is None:
        return _retry(lambda: fs.cat_file(p, **_left(fs)), path)

    def first() -> bytes:
        try:
            return fs.cat_file(p, start=0, end=HEAD_BYTES, **_left(fs))
        except Exception as e:
            if status_of(e) == 416:  # an empty object has no first byte to ask for
                return b""
            raise

    head = _retry(first, path, ": first bytes")
    check(head)
    if len(head) != HEAD_BYTES:  # shorter: the whole file; longer: a server that ignores Range sent it all
        return head
    return _retry(lambda: fs.cat_file(p, **_left(fs)), path)


def read_many(paths: list[str], workers: int | None = None,
              check: Callable[[str, bytes], None] | None = None) -> Iterator[bytes]:
    """`read_bytes` of every path, yielded in order (fetched as `read_each` does). A path's error
    (FileNotFoundError, RemoteReadError...) is raised when the iteration reaches it, as reading one
    by one would; leaving early cancels the fetches not yet started."""
    with contextlib.closing(read_each(paths, workers, check)) as each:
        for got in each:
            if isinstance(got, Exception):
                raise got
            yield got


def read_each(paths: list[str], workers: int | None = None,
              check: Callable[[str, bytes], None] | None = None) -> Iterator[bytes | Exception]:
    """`read_bytes` of every path in order, each its bytes or the exception reading it raised (so
    one missing file does not end the others). Remote paths are fetched concurrently, at most
    `workers` (SCR_FT_REMOTE_FETCHES, default 8) at a time, so many small files cost about one
    round trip per `workers` files, not one each. `check(path, head)`: see read_bytes."""
    workers = int(workers or remote_fetches())

    def one(p: str) -> bytes | Exception:
        try:
            return read_bytes(p, None if check is None else lambda head: check(p, head))
        except Exception as e:  # noqa: BLE001 - handed to the caller in the path's place
            return e

    if len(paths) < 2 or workers < 2 or not any(is_remote(p) for p in paths):
        yield from (one(p) for p in paths)
        return
    with ThreadPoolExecutor(min(workers, len(paths)), thread_name_prefix="scr-ft-fetch") as pool:
        futures = [pool.submit(one, p) for p in paths]
        try:
            for f in futures:
                yield f.result()
        finally:
            for f in futures:
                f.cancel()


_HELD: dict[str, bytes] | None = None  # url -> the file's bytes, fetched ahead (inside `holding`)


@contextlib.contextmanager
def holding(files: dict[str, tuple[dict | None, bytes]]) -> Iterator[None]:
    """Inside (and inside `remembering`), reads of these remote files (url -> (info, bytes), what
    `fetch_ahead` gave) are served from their bytes, and their info from the info given: no
    request, no client. A file not given is read from the store as usual."""
    global _HELD
    if not files or _REMEMBERED is None:
        yield
        return
    for url, (found, _) in files.items():
        if found is not None:
            remember(url, found)
    outer, _HELD = _HELD, {url: data for url, (_, data) in files.items()}
    try:
        yield
    finally:
        _HELD = outer


def fetch_ahead(files: list[tuple[str, dict | None, bool]], budget: int = AHEAD_BYTES
                ) -> dict[str, tuple[dict | None, bytes]]:
    """The bytes of the small remote files among `files` ((url, info or None, whether its reader
    needs its info)), fetched concurrently (SCR_FT_REMOTE_FETCHES at a time), for `holding`: what a
    build's coordinator fetches for a shard while workers decode others. A file with its info is
    fetched in one GET of that version when it is at most RANGE_BYTES; one without, when its
    reader needs the info, is looked up first; one whose reader does not is asked for its first
    HEAD_BYTES and held only if that was all of it. A file that is larger, past `budget`, or that
    fails (once: no retry here) is left out: its reader fetches it, and reports what fails."""
    todo = list({url: (url, found, needs) for url, found, needs in files if is_remote(url)}.values())
    if not todo:
        return {}

    def one(url: str, found: dict | None, needs_info: bool) -> tuple[str, dict | None, bytes] | None:
        try:
            if found is None and needs_info:
                found = _ask_info(url, tries=1)
            if found is None:
                fs, p = filesystem(url)
                head = fs.cat_file(p, start=0, end=HEAD_BYTES)
                return (url, None, head) if len(head) < HEAD_BYTES else None
            if found.get("type") != "file" or int(found.get("size") or 0) > RANGE_BYTES:
                return None
            return url, found, RangeFile(url, int(found["size"]), retries=1, etag=etag_of(found)).readall()
        except Exception:  # noqa: BLE001 - left to the reader, whose error is the one recorded
            return None

    out, total = {}, 0
    with ThreadPoolExecutor(min(len(todo), remote_fetches()), thread_name_prefix="scr-ft-ahead") as pool:
        for got in pool.map(lambda f: one(*f), todo):
            if got is not None and total + len(got[2]) <= budget:
                out[got[0]] = (got[1], got[2])
                total += len(got[2])
    return out


class RangeFile(io.RawIOBase):
    """A seekable, read-only remote file read by byte ranges.

    Every read asks for exactly the bytes between the position and the end of the file (or of
    the request); a failed or short answer is retried (with backoff) and, after the last try,
    raises RemoteReadError naming the file and offset.
    """

    def __init__(self, url: str, size: int, retries: int | None = None, etag: str | None = None):
        self.url, self.size, self.pos = url, int(size), 0
        self.retries = max(1, int(retries or remote_retries()))
        self.fs, self._path = filesystem(url)
        self.requests = 0  # ranged GETs made (for tests and benches)
        self._last: tuple[int, bytes] = (0, b"")  # (offset, bytes) of the last ranged GET
        # every range of one open must come from one version: http servers and S3 refuse (412) a
        # range of another (If-Match); other stores are asked again when the file is closed
        protocol = url.split("://", 1)[0]
        self.etag = etag if protocol in ("http", "https", "s3", "s3a") else None
        self._match = {"headers": {"If-Match": etag}} if etag and protocol in ("http", "https") else {}

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self.pos

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self.pos, io.SEEK_END: self.size}[whence]
        self.pos = max(0, base + offset)
        return self.pos

    def readinto(self, buffer) -> int:
        want = min(len(buffer), self.size - self.pos)
        if want <= 0:
            return 0
        if not self._holds(self.pos):
            self._last = (self.pos, self._range(self.pos, self.pos + want))
        start, data = self._last
        got = data[self.pos - start : self.pos - start + want]  # short when the block ends first
        buffer[: len(got)] = got
        self.pos += len(got)
        return len(got)

    def readall(self) -> bytes:  # one request for the rest of the file, not one per 8 KiB
        if self.pos >= self.size:
            return b""
        start, data = self._last
        data = data[self.pos - start :] if self._holds(self.pos) and start + len(data) == self.size \
            else self._range(self.pos, self.size)
        self.pos += len(data)
        return data

    def _holds(self, pos: int) -> bool:
        """The last block fetched covers `pos`: a demuxer seeking back into bytes it was just sent
        (an MP4's moov at the end, then its mdat) is served from them, not by another request."""
        start, data = self._last
        return start <= pos < start + len(data)

    def _range(self, start: int, end: int) -> bytes:
        def get() -> bytes:
            self.requests += 1
            if self.etag and not self._match:  # s3fs's cat_file passes no conditions: its own call, with one
                from fsspec.asyn import sync

                data = sync(self.fs.loop, self._s3_range, start, end, **_left(self.fs))
            else:
                data = self.fs.cat_file(self._path, start=start, end=end, **self._match, **_left(self.fs))
            if len(data) == end - start:
                return data
            if len(data) == self.size > end - start:
                return data[start:end]  # a server that ignores Range (python -m http.server) sends it all
            raise RemoteReadError(f"got {len(data)} of {end - start} bytes")

        return _retry(get, self.url, f": bytes {start}-{end}", self.retries)

    async def _s3_range(self, start: int, end: int) -> bytes:
        bucket, key, _ = self.fs.split_path(self._path)
        resp = await self.fs._call_s3("get_object", Bucket=bucket, Key=key, Range=f"bytes={start}-{end - 1}",
                                      IfMatch=self.etag)
        try:
            return await resp["Body"].read()
        finally:
            resp["Body"].close()


def etag_of(found: dict) -> str | None:
    """The ETag of an object's info (what If-Match takes), if the store gave one."""
    return found.get("ETag") or found.get("etag")


def download(url: str, dest: Path, size: int | None = None, etag: str | None = None) -> str:
    """Copy a remote file to the local `dest` by ranges (each retried, each of the version
    `etag` names when given), written under its temporary name and renamed; returns the sha256 of
    the bytes written."""
    if size is None:
        found = info(url)
        if found is None:
            raise FileNotFoundError(f"{url}: no such file")
        size, etag = int(found["size"]), etag_of(found)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(tmp_name(dest.name))
    src, digest = RangeFile(url, size, etag=etag), hashlib.sha256()
    try:
        with open(tmp, "wb") as out:
            while block := src.read(RANGE_BYTES):
                digest.update(block)
                out.write(block)
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)
    return digest.hexdigest()


class MediaCache:
    """A local copy of remote files that are read more than once, bounded to `max_bytes`.

    A file's entry is named by the sha256 of its URL, size and ETag (or modification time), so a
    changed remote file is fetched again. Entries are written to a temporary name and renamed:
    a killed run leaves no half file behind that a later run would trust.
    """

    def __init__(self, root: Path | None = None, max_bytes: int | None = None):
        self.root = Path(root or cache_dir()) / "media"
        gb = cache_gb()
        self.max_bytes = int(max_bytes if max_bytes is not None else gb * 1e9)
        self.seen: set[str] = set()

    def key(self, url: str, info: dict) -> str:
        tag = info.get("ETag") or info.get("etag") or info.get("LastModified") or info.get("mtime") or ""
        return hashlib.sha256(f"{url}\0{info.get('size')}\0{tag}".encode()).hexdigest()[:32]

    def path(self, url: str, info: dict) -> Path:
        return self.root / self.key(url, info)

    @staticmethod
    def digest_path(entry: Path) -> Path:
        return entry.with_name(f".{entry.name}.sha256")

    def intact(self, entry: Path, size: int) -> bool:
        """The entry holds the bytes it was stored with: its size, and the sha256 kept beside it."""
        stored = self.digest_path(entry)
        if not (entry.is_file() and stored.is_file() and entry.stat().st_size == size):
            return False
        return sha256_file(entry) == stored.read_text().strip()

    def fetch(self, url: str, info: dict) -> Path:
        """The cached copy, verified against its digest; downloaded again (by ranges, each
        retried) when missing or damaged."""
        final = self.path(url, info)
        if self.intact(final, int(info["size"])):
            os.utime(final)  # recently used: evicted last
            return final
        digest = download(url, final, int(info["size"]), etag_of(info))  # the version the entry is named for
        write_bytes_atomic(self.digest_path(final), (digest + "\n").encode())
        self.evict(keep=final)
        return final

    def evict(self, keep: Path | None = None) -> None:
        files = [p for p in self.root.iterdir() if p.is_file() and not p.name.startswith(".")]
        total = sum(p.stat().st_size for p in files)
        for p in sorted(files, key=lambda p: p.stat().st_mtime):
            if total <= self.max_bytes:
                break
            if p != keep:
                total -= p.stat().st_size
                p.unlink(missing_ok=True)
                self.digest_path(p).unlink(missing_ok=True)

    def open(self, url: str, count: bool = True) -> io.BufferedIOBase:
        """A binary, seekable file: the cached copy if there is one, else ranged reads the first
        time and a cached copy from the second open on (in this process, or in any process once
        the copy exists). `count=False`: a second handle of the same reader (a video's demux-only
        probe), which is not a second read of the file."""
        found = info(url)
        if found is None or found.get("type") == "directory":
            raise FileNotFoundError(f"{url}: no such file")
        cached = self.path(url, found)
        if cached.is_file() or (count and url in self.seen):
            return open(self.fetch(url, found), "rb")
        if count:
            self.seen.add(url)
        return _Pinned(RangeFile(url, found["size"], etag=etag_of(found)), url, version_of(found))


class _Pinned(io.BufferedReader):
    """A remote file read by ranges. Where the store gave no ETag to condition each range on
    (RangeFile.etag), its version is asked again when it is closed: ranges from two versions (an
    object rewritten while it was read) raise RemoteChanged there."""

    def __init__(self, raw: RangeFile, url: str, version: tuple):
        super().__init__(raw, buffer_size=RANGE_BYTES)
        self.url, self.version = url, version
        self._check = raw.etag is None

    def __del__(self) -> None:
        # dropped unclosed (a tarfile leaves its file object open): nothing to report to, and at
        # interpreter exit the client's event loop is gone (a request would wait forever)
        self._check = False
        super().__del__()

    def close(self) -> None:
        if not self.closed:
            super().close()
            if not self._check:
                return
            fs, p = filesystem(self.url)
            fs.invalidate_cache(p)  # s3fs answers info from its listings cache otherwise
            now = version_of(_retry(lambda: fs.info(p, **_left(fs)), self.url, ": info"))
            if now != self.version:
                raise RemoteChanged(f"{self.url}: changed while it was read (was {self.version}, now {now}): "
                                    "its ranges may come from two versions")


_CACHE: MediaCache | None = None


def media_cache() -> MediaCache:
    global _CACHE
    if _CACHE is None or _CACHE.root != cache_dir() / "media":  # the env may change (tests)
        _CACHE = MediaCache()
    return _CACHE


def open_input(path: str, count: bool = True) -> io.BufferedIOBase:
    """A binary, seekable file for reading: `open(path, "rb")` for local paths, else see MediaCache.open."""
    if not is_remote(path):
        return open(local_path(path), "rb")
    if _HELD and path in _HELD:
        if info(path) is None:  # its version looked up (and pinned, recorded) like any other's
            raise FileNotFoundError(f"{path}: no such file")
        return io.BytesIO(_HELD[path])
    return media_cache().open(path, count)


def local_copy(path: str) -> str:
    """A local file path holding `path`'s bytes, for readers that take only file names (OpenCV's
    video reader): the path itself when local, else the cached copy."""
    if not is_remote(path):
        return local_path(path)
    found = info(path)
    if found is None:
        raise FileNotFoundError(f"{path}: no such file")
    return str(media_cache().fetch(path, found))


def sha256_stream(f, chunk: int = 1 << 20) -> str:
    """sha256 of everything left in a binary file object."""
    h = hashlib.sha256()
    while block := f.read(chunk):
        h.update(block)
    return h.hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    """sha256 of a local file or of a remote one (streamed by ranged reads)."""
    text = str(path)
    if not is_remote(text):
        with open(local_path(text), "rb") as f:
            return sha256_stream(f)
    found = info(text)
    if found is None:
        raise FileNotFoundError(f"{text}: no such file")
    with io.BufferedReader(RangeFile(text, found["size"]), buffer_size=RANGE_BYTES) as f:
        return sha256_stream(f)


# --- writing -----------------------------------------------------------------------------------

def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Readers never see a partial file. Local: written to its temporary sibling, fsynced, renamed.
    Remote: one PUT, retried (an object appears whole or not at all)."""
    text = str(path)
    if is_remote(text):
        fs, p = filesystem(text)
        _retry(lambda: fs.pipe_file(p, data), text, " (write)")
        return
    target = Path(local_path(text))
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(tmp_name(target.name))
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


def json_bytes(obj: Any) -> bytes:
    """The bytes every JSON file scr-ft writes is (indented, key order kept, final newline)."""
    return (json.dumps(obj, indent=2) + "\n").encode()


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    write_bytes_atomic(path, json_bytes(obj))


def parquet_bytes(table: pa.Table, row_group_size: int = 256) -> bytes:
    """The bytes every Parquet file scr-ft writes is (zstd)."""
    sink = pa.BufferOutputStream()
    if table.num_rows:
        pq.write_table(table, sink, row_group_size=row_group_size, compression="zstd")
    else:  # no row group at all: readers that size batches by the first row group (datasets) skip it
        pq.ParquetWriter(sink, table.schema, compression="zstd").close()
    return sink.getvalue().to_pybytes()


def write_parquet_atomic(path: str | os.PathLike, table: pa.Table, row_group_size: int = 256) -> None:
    write_bytes_atomic(path, parquet_bytes(table, row_group_size))


def delete_file(path: str) -> None:
    """Remove a file if it is there."""
    if is_remote(path):
        if is_file(path):
            fs, p = filesystem(path)
            fs.rm_file(p)
        return
    Path(local_path(path)).unlink(missing_ok=True)


def delete_dir(path: str) -> None:
    """Remove a folder and everything in it, if it is there."""
    if is_remote(path):
        if is_dir(path):
            fs, p = filesystem(path)
            fs.rm(p, recursive=True)
        return
    import shutil

    if os.path.isdir(local_path(path)):
        shutil.rmtree(local_path(path))


def make_dirs(path: str) -> None:
    if is_remote(path):
        fs, p = filesystem(path)
        with contextlib.suppress(FileExistsError):
            fs.makedirs(p, exist_ok=True)  # object stores: nothing to make (a prefix exists by its keys)
        return
    os.makedirs(local_path(path), exist_ok=True)


# --- the rooted folder -------------------------------------------------------------------------

class Folder:
    """One location (a local path, `file://`, `s3://`, `gs://`, `memory://`, ...) that files are
    read from and written to by paths relative to it; every relative path passes `inside`.

    Writes are atomic per file (see `write_bytes_atomic`). On an object store a folder is made
    complete by writing its data first and its summary last: the build writes each shard before
    its stats file and manifest.json after every shard, so a reader never trusts a half folder.
    """

    def __init__(self, location: str | os.PathLike):
        self.location = str(location)
        self.is_local = not is_remote(self.location)
        self.root = str(Path(local_path(self.location)).absolute()) if self.is_local else self.location.rstrip("/")

    def __repr__(self) -> str:
        return f"Folder({self.location!r})"

    def path(self, rel: str = "") -> str:
        """Path (local) or URL (remote) of `rel`; PathEscape when it would lead out of the folder."""
        return inside(self.root, rel) if rel else self.root

    def uri(self, rel: str = "") -> str:
        return self.location.rstrip("/") + (f"/{rel}" if rel else "")

    def exists(self, rel: str = "") -> bool:
        return exists(self.path(rel))

    def is_file(self, rel: str) -> bool:
        return is_file(self.path(rel))

    def is_empty(self) -> bool:
        return not self.exists() or not self.list("")

    def list(self, rel: str) -> list[str]:
        """Names of the entries directly under `rel` (empty if it does not exist)."""
        where = self.path(rel)
        return sorted(listdir(where)) if is_dir(where) else []

    def read_bytes(self, rel: str) -> bytes:
        return read_bytes(self.path(rel))

    def read_text(self, rel: str) -> str:
        return self.read_bytes(rel).decode()

    def mkdir(self, rel: str = "") -> None:
        make_dirs(self.path(rel))

    def write_bytes_atomic(self, rel: str, data: bytes) -> None:
        write_bytes_atomic(self.path(rel), data)

    def write_json_atomic(self, rel: str, obj: Any) -> None:
        write_json_atomic(self.path(rel), obj)

    def write_parquet_atomic(self, rel: str, table: pa.Table, row_group_size: int = 256) -> None:
        write_parquet_atomic(self.path(rel), table, row_group_size)

    def read_parquet(self, rel: str, columns: list[str] | None = None) -> pa.Table:
        where = self.path(rel)
        if self.is_local:
            return pq.read_table(where, columns=columns)
        with open_input(where, count=False) as f:
            return pq.read_table(f, columns=columns)

    def parquet_rows(self, rel: str) -> int:
        where = self.path(rel)
        if self.is_local:
            return pq.read_metadata(where).num_rows
        with open_input(where, count=False) as f:
            return pq.ParquetFile(f).metadata.num_rows

    def sha256(self, rel: str) -> str:
        return sha256_file(self.path(rel))

    def delete(self, rel: str) -> None:
        delete_file(self.path(rel))

    def delete_dir(self, rel: str) -> None:
        delete_dir(self.path(rel))


# --- sealed folders ----------------------------------------------------------------------------

def listing(folder: str | os.PathLike, skip: Iterable[str] = ()) -> dict[str, dict[str, Any]]:
    """{relative path: {"size", "sha256"}} of every file under the local `folder`, sorted, except
    the relative paths in `skip` (the listing file itself)."""
    root, skip = Path(folder), set(skip)
    return {rel: {"size": p.stat().st_size, "sha256": sha256_file(p)}
            for p in sorted(root.rglob("*"))
            if p.is_file() and (rel := p.relative_to(root).as_posix()) not in skip}


def seal(folder: str | os.PathLike, listed_in: str, wrap: Callable[[dict], Any] = lambda files: {"files": files}
         ) -> dict[str, dict[str, Any]]:
    """Write `folder`'s listing (sizes and sha256 of every other file) to `folder/listed_in`, last
    and atomically: the folder counts as complete from then on. `wrap` shapes the JSON document.
    Returns the listing."""
    files = listing(folder, skip=[listed_in])
    write_json_atomic(Path(folder) / listed_in, wrap(files))
    return files


def _size(path: str) -> int | None:
    """Bytes of the file at `path` (local or remote), None when no file is there."""
    if not is_remote(path):
        return os.path.getsize(path) if os.path.isfile(path) else None
    found = info(path)
    return int(found["size"]) if found is not None and found.get("type") == "file" else None


def sealed_problems(folder: str | os.PathLike, expected: dict[str, dict[str, Any]], listed_in: str,
                    hashes: bool = True, only: tuple[str, ...] | None = None,
                    extra: Iterable[str] | None = None, name: Callable[[str], str] = str,
                    missing: str = "{name}: missing") -> list[str]:
    """Why `folder` (local or remote) does not hold what its listing `expected` ({rel: {"size"?,
    "sha256"?}}) says, one line per file, naming it (`name(rel)`: the relative path, or a caller's
    form of it such as a URL) and `listed_in` (the listing's file name); [] when it does.

    Every listed path must stay inside the folder (a listing is data). Sizes are checked where
    listed; sha256 with `hashes` (only for paths starting with one of `only`, when given). `extra`:
    the files actually there, each one not listed is a problem too (an export is closed: nothing
    may be added to it). `missing`: the line for a missing file (its callers' wording, kept)."""
    problems = []
    root = str(folder)
    for rel, entry in expected.items():
        try:
            path = inside(root, rel, real=not is_remote(root))
        except PathEscape as e:
            problems.append(f"{listed_in}: {e}")
            continue
        size = _size(path)
        if size is None:
            problems.append(missing.format(name=name(rel)))
        elif "size" in entry and size != entry["size"]:
            problems.append(f"{name(rel)} has {size} bytes, {listed_in} says {entry['size']}")
        elif hashes and (only is None or rel.startswith(only)) and sha256_file(path) != entry.get("sha256"):
            problems.append(f"{name(rel)}: sha256 differs from {listed_in}")
    problems += [f"{name(rel)}: not listed in {listed_in} (file added after it was written)"
                 for rel in (extra or ()) if rel not in expected]
    return problems
