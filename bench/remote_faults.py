"""Remote fault cases: builds and reads from data behind servers on 127.0.0.1 that misbehave.

    python bench/remote_faults.py                  # every case
    python bench/remote_faults.py -k escape        # cases whose name holds a word
    python bench/remote_faults.py --code DIR       # run the scr-ft found in DIR (an older checkout)

Servers started here: moto's S3 API (as tests/remote_servers.py does), a file server with Range,
ETag and HTML listings, and fault rules put in front of either (5xx / 429 / SlowDown answers, no
Content-Length, headers trickled one byte a second, connections that never answer, objects
rewritten between two reads). Each case runs `scr-ft` in its own process group under a time bound
and is judged:

- clean: the right outcome, nothing to recover (rows equal to the local build, or one clear error /
  the right errors row for what is really wrong);
- recovered: a transient fault was retried and the result equals the local build;
- crash: a traceback, an `unexpected_error` row, or an exit status other than 0 / 2;
- hang: still running at the bound (killed);
- silent: exit 0 (or a refusal) that hides what happened: wrong rows, a wrong failure reason,
  a bound applied after the whole body was fetched, a file written where it should not be.
"""

from __future__ import annotations

import argparse
import contextlib
import email.utils
import hashlib
import http.client
import http.server
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.remote_servers import free_port

BOUND_S = 40.0  # per case; every healthy case here ends in a few seconds


# ---------------------------------------------------------------- fault rules


@dataclass
class Rule:
    """`action` for requests whose method is `method` ("*": any) and whose decoded path contains
    `match`; `times` requests at most (None: all), after `after` matching requests went through."""

    match: str
    action: str  # status | trickle | blackhole | no_length | norange | slow_body | rewrite
    method: str = "*"
    times: int | None = None
    after: int = 0
    code: int = 503
    body: bytes = b""
    seen: int = 0
    hits: int = 0

    def applies(self, method: str, path: str) -> bool:
        if (self.method != "*" and self.method != method) or self.match not in path:
            return False
        self.seen += 1
        if self.seen <= self.after or (self.times is not None and self.hits >= self.times):
            return False
        self.hits += 1
        return True


SLOWDOWN = (b'<?xml version="1.0" encoding="UTF-8"?><Error><Code>SlowDown</Code>'
            b"<Message>Please reduce your request rate.</Message></Error>")
INTERNAL = b'<?xml version="1.0" encoding="UTF-8"?><Error><Code>InternalError</Code><Message>oops</Message></Error>'
DENIED = (b'<?xml version="1.0" encoding="UTF-8"?><Error><Code>InvalidAccessKeyId</Code>'
          b"<Message>The AWS Access Key Id you provided does not exist in our records.</Message></Error>")


class Faults:
    def __init__(self):
        self.rules: list[Rule] = []
        self.sent: dict[str, int] = {}  # decoded path -> body bytes sent
        self.lock = threading.Lock()

    def pick(self, method: str, path: str) -> Rule | None:
        with self.lock:
            for rule in self.rules:
                if rule.applies(method, path):
                    return rule
        return None

    def count(self, path: str, n: int) -> None:
        with self.lock:
            self.sent[path] = self.sent.get(path, 0) + n

    def reset(self) -> None:
        with self.lock:
            self.rules, self.sent = [], {}


def _trickle(wfile, data: bytes, pause: float, limit_s: float = 600) -> None:
    t0 = time.monotonic()
    for i in range(len(data)):
        wfile.write(data[i:i + 1])
        wfile.flush()
        time.sleep(pause)
        if time.monotonic() - t0 > limit_s:
            return


def _flip(data: bytes) -> bytes:
    """Same size, other bytes from the middle on (a rewritten object)."""
    mid = len(data) // 2
    return data[:mid] + bytes(b ^ 0x5A for b in data[mid:mid + 4096]) + data[mid + 4096:]


class _FaultMixin:
    faults: Faults

    def log_message(self, *args) -> None:
        pass

    def _decoded(self) -> str:
        return urllib.parse.unquote(urllib.parse.urlsplit(self.path).path)

    def _raw_response(self, code: int, headers: list[tuple[str, str]], body: bytes, rule: Rule | None,
                      head: bool) -> None:
        lines = [f"HTTP/1.1 {code} {http.client.responses.get(code, 'X')}"] + [f"{k}: {v}" for k, v in headers]
        raw = ("\r\n".join(lines) + "\r\n\r\n").encode()
        action = rule.action if rule else ""
        if action == "blackhole":
            time.sleep(600)
            return
        if action == "trickle":
            _trickle(self.wfile, raw, 1.0)
        else:
            self.wfile.write(raw)
        if head:
            return
        if action == "slow_body":
            _trickle(self.wfile, body, 0.5)
        else:
            self.wfile.write(body)
        self.faults.count(self._decoded(), len(body))
        self.close_connection = True

    def _fault_status(self, rule: Rule, head: bool) -> None:
        body = rule.body or f"error {rule.code}\n".encode()
        self._raw_response(rule.code, [("Content-Type", "application/xml"), ("Content-Length", str(len(body))),
                                       ("Connection", "close")], b"" if head else body, None, head)


class FileHandler(_FaultMixin, http.server.SimpleHTTPRequestHandler):
    """A folder over HTTP with Range, ETag, Last-Modified and HTML listings; `faults` apply first."""

    root: str

    def __init__(self, *args, **kwargs):
        super().__init__(*args, directory=self.root, **kwargs)

    versions: dict[str, bytes]  # decoded path -> bytes served instead of the file (a rewrite)

    def do_HEAD(self):
        self._serve(head=True)

    def do_GET(self):
        self._serve(head=False)

    def _serve(self, head: bool) -> None:
        path = self._decoded()
        rule = self.faults.pick(self.command, path)
        if rule and rule.action == "status":
            return self._fault_status(rule, head)
        if rule and rule.action == "rewrite":
            local = Path(self.translate_path(self.path))
            self.versions[path] = _flip(self.versions.get(path) or local.read_bytes())
            rule = None
        local = Path(self.translate_path(self.path))
        if local.is_dir() or not local.exists():
            if rule and rule.action in ("trickle", "blackhole"):
                return self._raw_response(404, [("Content-Length", "0")], b"", rule, True)
            return super().do_HEAD() if head else super().do_GET()
        data = self.versions.get(path) or local.read_bytes()
        etag = '"' + hashlib.md5(data).hexdigest() + '"'
        if self.headers.get("If-Match") not in (None, "*", etag):  # RFC 9110: another version: 412
            return self._fault_status(Rule("", "status", code=412), head)
        mtime = local.stat().st_mtime + (1 if path in self.versions else 0)
        headers = [("Content-Type", "application/octet-stream"), ("ETag", etag),
                   ("Last-Modified", email.utils.formatdate(mtime, usegmt=True)), ("Connection", "close")]
        code, body = 200, data
        rng = self.headers.get("Range")
        if rng and rng.startswith("bytes=") and not (rule and rule.action == "norange"):
            a, _, b = rng[6:].partition("-")
            start = int(a) if a else max(0, len(data) - int(b))
            end = min(int(b), len(data) - 1) if (a and b) else len(data) - 1
            code, body = 206, data[start:end + 1]
            headers.append(("Content-Range", f"bytes {start}-{end}/{len(data)}"))
        headers.append(("Accept-Ranges", "bytes"))
        if not (rule and rule.action == "no_length"):
            headers.append(("Content-Length", str(len(body))))
        self._raw_response(code, headers, b"" if head else body, rule, head)


class ProxyHandler(_FaultMixin, http.server.BaseHTTPRequestHandler):
    """Every request forwarded to `upstream` (moto), `faults` first; `on_rewrite(path)` is called
    for a rewrite rule before the request is forwarded."""

    upstream: tuple[str, int]
    on_rewrite: Callable[[str], None]
    protocol_version = "HTTP/1.1"

    def _body(self) -> bytes:
        if self.headers.get("Transfer-Encoding", "").lower() == "chunked":
            out = b""
            while True:
                size = int(self.rfile.readline().split(b";")[0].strip() or b"0", 16)
                if not size:
                    self.rfile.readline()
                    return out
                out += self.rfile.read(size)
                self.rfile.readline()
        return self.rfile.read(int(self.headers.get("Content-Length") or 0))

    def _forward(self) -> None:
        body = self._body()
        path, head = self._decoded(), self.command == "HEAD"
        rule = self.faults.pick(self.command, path)
        if rule and rule.action == "status":
            return self._fault_status(rule, head)
        if rule and rule.action == "rewrite":
            self.on_rewrite(path)
            rule = None
        conn = http.client.HTTPConnection(*self.upstream, timeout=60)
        headers = {k: v for k, v in self.headers.items() if k.lower() not in ("transfer-encoding", "connection")}
        if body or self.command in ("PUT", "POST"):
            headers["Content-Length"] = str(len(body))
        conn.request(self.command, self.path, body=body, headers=headers)
        resp = conn.getresponse()
        data = resp.read()
        conn.close()
        out = [(k, v) for k, v in resp.getheaders() if k.lower() not in ("transfer-encoding", "connection",
                                                                           "content-length")]
        if not (rule and rule.action == "no_length"):
            out.append(("Content-Length", resp.getheader("Content-Length") if head else str(len(data))))
        out.append(("Connection", "close"))
        self._raw_response(resp.status, [h for h in out if h[1] is not None], b"" if head else data, rule, head)

    do_GET = do_HEAD = do_PUT = do_POST = do_DELETE = _forward


def serve(handler: type, **attrs) -> tuple[http.server.ThreadingHTTPServer, str]:
    cls = type("H", (handler,), attrs)
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), cls)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, f"http://127.0.0.1:{server.server_address[1]}"


# ---------------------------------------------------------------- cases


@dataclass
class Env:
    work: Path
    data: Path  # the sample data (also served over http and uploaded to s3://lab/sample)
    http: str  # the sample data over http
    served: str  # the http server's root ({served}/cases/NAME: a case's own copy)
    versions: dict
    s3_direct: str  # moto
    s3_proxy: str  # moto behind the fault rules
    http_faults: Faults
    s3_faults: Faults
    code: str | None
    refs: dict[str, dict] = field(default_factory=dict)

    def recipe(self, root: str, sources: tuple[str, ...] = ("epic", "ssv2", "bridge"), **top) -> dict:
        src = {"epic": {"kind": "epic_kitchens_100", "annotations": f"{root}/EPIC_100_train.csv",
                        "media": f"{root}/EPIC-KITCHENS"},
               "ssv2": {"kind": "ssv2", "annotations": f"{root}/labels/train.json",
                        "media": f"{root}/20bn-something-something-v2"},
               "bridge": {"kind": "bridge_v2", "media": f"{root}/bridge/raw"}}
        return {"name": "faults", "seed": 0, "clips_per_shard": 3, "clip_timeout_s": 30, **top,
                "sources": [src[s] for s in sources]}


@dataclass
class Outcome:
    rc: int | None
    out: str
    err: str
    seconds: float

    @property
    def hung(self) -> bool:
        return self.rc is None

    @property
    def traceback(self) -> bool:
        return "Traceback (most recent call last)" in self.err or "Traceback (most recent call last)" in self.out


RUNS: list[Outcome] = []  # the runs of the current case (-v prints them)


def scr_ft(env: Env, args: list[str], extra_env: dict | None = None, cwd: Path | None = None,
           bound: float = BOUND_S) -> Outcome:
    e = {k: v for k, v in os.environ.items() if not k.startswith("SCR_FT_")}
    e.update(AWS_ACCESS_KEY_ID="testing", AWS_SECRET_ACCESS_KEY="testing", AWS_DEFAULT_REGION="us-east-1",
             AWS_ENDPOINT_URL=env.s3_direct, SCR_FT_CACHE_DIR=str(Path(tempfile.mkdtemp(dir=env.work))),
             PYTHONPATH=env.code or str(REPO))
    e.update({k: v for k, v in (extra_env or {}).items() if v is not None})
    for k, v in (extra_env or {}).items():
        if v is None:
            e.pop(k, None)
    # every thread's stack on stderr shortly before the bound: a hang says where it waits
    code = (f"import faulthandler, sys; faulthandler.dump_traceback_later({max(1.0, bound - 2)}); "
            "from scr_ft.cli import main; sys.exit(main())")
    cmd = [sys.executable, "-c", code, *map(str, args)]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, env=e, cwd=cwd or env.work, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True, text=True)
    try:
        out, err = proc.communicate(timeout=bound)
        rc = proc.returncode
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        rc = None
    RUNS.append(res := Outcome(rc, out, err, time.monotonic() - t0))
    return res


def write_recipe(env: Env, name: str, data: dict) -> Path:
    import yaml

    path = env.work / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def shards(out: Path) -> dict[str, bytes]:
    d = out / "shards"
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())} if d.is_dir() else {}


def errors(out: Path) -> list[dict]:
    import pyarrow.parquet as pq

    if not (out / "errors").exists():
        return []
    return pq.read_table(out / "errors").to_pylist()


def reference(env: Env, sources: tuple[str, ...], **top) -> dict:
    """Shards and errors of the same recipe built from the local folder."""
    key = json.dumps([sources, top], sort_keys=True)
    if key not in env.refs:
        out = env.work / f"ref-{len(env.refs)}"
        recipe = write_recipe(env, f"ref-{len(env.refs)}", env.recipe(str(env.data), sources, **top))
        res = scr_ft(env, ["build-dataset", recipe, "--out", out, "--workers", "0", "--quiet"])
        assert res.rc == 0, res.err
        env.refs[key] = {"shards": shards(out), "errors": sorted((e["source"], e["reason"]) for e in errors(out))}
    return env.refs[key]


@dataclass
class Case:
    name: str
    klass: str
    run: Callable[[Env], tuple[str, str]]  # -> (verdict, why)


CASES: list[Case] = []


def case(name: str, klass: str):
    def deco(fn):
        CASES.append(Case(name, klass, fn))
        return fn

    return deco


def tail(res: Outcome, out: Path | None = None) -> str:
    """What a crash looked like: an unexpected_error row's detail, else stderr's last line."""
    rows = [e for e in errors(out) if e["reason"] == "unexpected_error"] if out is not None else []
    if rows:
        return f"unexpected_error: {rows[0]['detail'][:140]}"
    if res.hung:
        return f"still running after {res.seconds:.0f} s: {(res.err.strip().splitlines() or [''])[-1][:120]}"
    return (res.err.strip().splitlines() or [f"exit {res.rc}"])[-1][:160]


def crashed(res: Outcome, out: Path | None = None) -> str | None:
    if res.hung:
        return "hang"
    if res.traceback or res.rc not in (0, 2):
        return "crash"
    if out is not None and any(e["reason"] == "unexpected_error" for e in errors(out)):
        return "crash"
    return None


def build(env: Env, name: str, root: str, sources=("epic", "ssv2", "bridge"), extra_env=None, args=(),
          recipe: dict | None = None, **top) -> tuple[Outcome, Path]:
    out = env.work / f"out-{name}"
    shutil.rmtree(out, ignore_errors=True)
    path = write_recipe(env, name, recipe or env.recipe(root, sources, **top))
    res = scr_ft(env, ["build-dataset", path, "--out", out, "--workers", "0", "--quiet", *args], extra_env)
    return res, out


def expect_identical(env: Env, name: str, root: str, sources=("epic", "ssv2", "bridge"), faulted: bool = True,
                     extra_env=None, **top) -> tuple[str, str]:
    """A transient fault (or none): the rows must equal the local build's."""
    res, out = build(env, name, root, sources, extra_env, **top)
    if bad := crashed(res, out):
        return bad, tail(res, out)
    ref = reference(env, sources, **top)
    if res.rc == 0 and shards(out) == ref["shards"]:
        return ("recovered" if faulted else "clean"), f"rows equal the local build ({res.seconds:.1f} s)"
    reasons = sorted({e["reason"] for e in errors(out)} - {r for _, r in ref["errors"]})
    if res.rc == 0 and reasons and set(reasons) <= {"remote_read"}:
        return "clean", f"transient failure recorded as {reasons} (resume retries it)"
    return "silent", f"rc {res.rc}, rows differ from the local build, new reasons {reasons}"


def expect_reason(env: Env, name: str, root: str, sources, reasons: set[str], extra_env=None, recipe=None,
                  error_ok: bool = False, **top) -> tuple[str, str]:
    """The faulted clips must fail with one of `reasons` (or, with error_ok, one clear `error:`)."""
    res, out = build(env, name, root, sources, extra_env, recipe=recipe, **top)
    if bad := crashed(res, out):
        return bad, tail(res, out)
    if res.rc == 2:
        line = next((x for x in res.err.splitlines() if x.startswith("error:")), "")
        if error_ok and line:
            return "clean", line[:160]
        return "silent" if not line else "clean", (line or res.err.strip()[-160:])[:160]
    ref = reference(env, sources, **{k: v for k, v in top.items()})
    got = {e["reason"] for e in errors(out)} - {r for _, r in ref["errors"]}
    if got and got <= reasons:
        return "clean", f"recorded as {sorted(got)}"
    return "silent", f"exit 0, reasons {sorted(got) or 'none new'} (wanted {sorted(reasons)})"


def expect_error(res: Outcome, words: tuple[str, ...] = ()) -> tuple[str, str]:
    """One clear `error:` line (exit 2) naming `words`."""
    if res.hung:
        return "hang", f"still running after {BOUND_S:.0f} s"
    if res.traceback or res.rc not in (0, 2):
        return "crash", (res.err.strip().splitlines() or ["?"])[-1][:160]
    lines = res.err.splitlines()
    at = next((i for i, x in enumerate(lines) if x.startswith("error:")), None)
    line = " ".join(x.strip() for x in lines[at:at + 3]) if at is not None else ""
    if res.rc == 2 and line and all(w in line for w in words):
        return "clean", line[:160]
    return "silent", f"rc {res.rc}: {(line or res.err.strip()[-120:] or res.out.strip()[-120:])[:160]}"


# -- escapes through a URL: a path read from data (the EPIC CSV) decoded by the server


def _epic_with(env: Env, name: str, pid: str, vid: str = "P01_01") -> Path:
    """A copy of the sample data whose EPIC CSV names `pid`/`vid` for every row, with a video
    planted outside the EPIC root (`outside/P01/videos/P01_01.MP4`)."""
    root = env.data.parent / "cases" / name
    if not root.exists():
        shutil.copytree(env.data, root)
        planted = root / "outside" / "P01" / "videos"
        planted.mkdir(parents=True)
        shutil.copy(env.data / "EPIC-KITCHENS/P01/videos/P01_01.MP4", planted / "P01_01.MP4")
        lines = (root / "EPIC_100_train.csv").read_text().splitlines()
        head, rows = lines[0], [r for r in lines[1:] if r.startswith("P01_01")]
        rows = [r.replace(",P01,P01_01,", f",{pid},{vid},") for r in rows]
        (root / "EPIC_100_train.csv").write_text("\n".join([head, *rows]) + "\n")
    return root


def _escape_case(pid: str, vid: str = "P01_01", s3: bool = False):
    def run(env: Env) -> tuple[str, str]:
        name = "esc-" + hashlib.md5(f"{pid}{vid}{s3}".encode()).hexdigest()[:8]
        root = _epic_with(env, name, pid, vid)
        if s3:
            _upload(env, root, f"cases/{name}")
            base = f"s3://lab/cases/{name}"
        else:
            base = f"{env.served}/cases/{name}"
        res, out = build(env, name, base, ("epic",))
        if bad := crashed(res, out):
            return bad, tail(res, out)
        got = shards(out)
        reasons = sorted({e["reason"] for e in errors(out)})
        if any(got.values()) and res.rc == 0 and _rows(out):
            return "silent", f"{_rows(out)} rows read through participant_id {pid!r} (reasons {reasons})"
        if res.rc == 2:
            return expect_error(res)
        return "clean", f"no rows; reasons {reasons}"

    return run


def _rows(out: Path) -> int:
    import pyarrow.parquet as pq

    d = out / "shards"
    return sum(pq.read_metadata(p).num_rows for p in d.iterdir()) if d.is_dir() else 0


for _pid, _vid, _s3, _label in [
    ("%2e%2e/outside/P01", "P01_01", False, "percent-dots"),
    ("%2E%2E/outside/P01", "P01_01", False, "percent-dots-upper"),
    ("..%2foutside%2fP01", "P01_01", False, "percent-slash"),
    ("%2e%2e%2foutside%2fP01", "P01_01", False, "all-percent"),
    ("..\\outside\\P01", "P01_01", False, "backslash"),
    ("/etc", "P01_01", False, "absolute"),
    ("P01", "P01_01.MP4?", False, "query-in-id"),
    ("P01", "P01_01.MP4#", False, "fragment-in-id"),
    ("%2e%2e/outside/P01", "P01_01", True, "percent-dots-s3"),
    ("%252e%252e/outside/P01", "P01_01", False, "double-encoded"),
]:
    case(f"escape/{_label}", "escape")(_escape_case(_pid, _vid, _s3))


def _upload(env: Env, folder: Path, prefix: str) -> None:
    import boto3

    s3 = boto3.client("s3", endpoint_url=env.s3_direct)
    for path in sorted(folder.rglob("*")):
        if path.is_file():
            s3.upload_file(str(path), "lab", f"{prefix}/{path.relative_to(folder).as_posix()}")


# -- two versions of one object


def _rewrite_case(match: str, after: int, sources: tuple[str, ...], s3: bool = False):
    def run(env: Env) -> tuple[str, str]:
        faults = env.s3_faults if s3 else env.http_faults
        faults.rules = [Rule(match, "rewrite", method="GET", after=after, times=1)]
        root = "s3://lab/sample" if s3 else env.http
        extra = {"AWS_ENDPOINT_URL": env.s3_proxy} if s3 else None
        name = "rw-" + hashlib.md5(f"{match}{after}{s3}".encode()).hexdigest()[:8]
        try:
            res, out = build(env, name, root, sources, extra)
        finally:
            faults.reset()
            if s3:
                _restore(env, match)
            env.versions.clear()
        if bad := crashed(res, out):
            return bad, tail(res, out)
        reasons = sorted({e["reason"] for e in errors(out)})
        if "remote_changed" in reasons or (res.rc == 2 and "changed" in res.err):
            return "clean", "the change was noticed: " + ", ".join(reasons)
        if res.rc == 0 and shards(out) == reference(env, sources)["shards"]:
            # the build had every byte it needed before the rewrite (one GET held the whole object)
            return "clean", "rows of one version: equal to the local build (read whole before the change)"
        return "silent", f"exit {res.rc}, object rewritten mid-build, reasons {reasons}"

    return run


def _restore(env: Env, path: str) -> None:
    import boto3

    key = path.split("/lab/", 1)[-1] if "/lab/" in path else path.lstrip("/").removeprefix("lab/")
    key = "sample/" + key.split("sample/", 1)[-1]
    local = env.data / key.removeprefix("sample/")
    boto3.client("s3", endpoint_url=env.s3_direct).upload_file(str(local), "lab", key)


case("versions/epic-tar-between-ranged-reads-http", "versions")(
    _rewrite_case("P02_101.tar", 1, ("epic",)))
case("versions/epic-video-after-first-read-http", "versions")(
    _rewrite_case("P01_01.MP4", 1, ("epic",)))
case("versions/ssv2-webm-between-plan-and-read-http", "versions")(
    _rewrite_case("1002.webm", 0, ("ssv2",)))
case("versions/epic-video-after-first-read-s3", "versions")(
    _rewrite_case("sample/EPIC-KITCHENS/P01/videos/P01_01.MP4", 1, ("epic",), s3=True))
case("versions/epic-tar-between-reads-s3", "versions")(
    _rewrite_case("sample/EPIC-KITCHENS/P02/rgb_frames/P02_101.tar", 1, ("epic",), s3=True))


@case("versions/resume-after-video-changed", "versions")
def _resume_changed(env: Env) -> tuple[str, str]:
    """A build whose P03 frames failed (503), then P01's video rewritten, then --resume."""
    env.http_faults.rules = [Rule("P03_03", "status", code=503)]
    res, out = build(env, "resume-changed", env.http, ("epic",))
    env.http_faults.reset()
    if bad := crashed(res, out):
        return bad, tail(res, out)
    env.versions["/data/EPIC-KITCHENS/P01/videos/P01_01.MP4"] = _flip((env.data / "EPIC-KITCHENS/P01/videos/P01_01.MP4")
                                                                 .read_bytes())
    path = env.work / "resume-changed.yaml"
    try:
        res = scr_ft(env, ["build-dataset", path, "--out", out, "--workers", "0", "--quiet", "--resume"])
    finally:
        env.versions.clear()
    if bad := crashed(res, out):
        return bad, tail(res, out)
    summary = json.loads((out / "manifest.json").read_text()) if (out / "manifest.json").exists() else {}
    if res.rc == 2 and "changed" in res.err:
        return "clean", next((x for x in res.err.splitlines() if x.startswith("error:")), "")[:160]
    if "versions" in json.dumps(summary) or "remote_changed" in {e["reason"] for e in errors(out)}:
        return "clean", "resume saw the new version"
    return "silent", f"resume exit {res.rc} with no word of the rewritten video"


# -- the media cache


@case("cache/entry-replaced-same-size", "cache")
def _cache_swap(env: Env) -> tuple[str, str]:
    cache = Path(tempfile.mkdtemp(dir=env.work))
    extra = {"SCR_FT_CACHE_DIR": str(cache)}
    res, out = build(env, "cache1", "s3://lab/sample", ("epic",), extra)
    entries = [p for p in (cache / "media").iterdir() if p.is_file()] if (cache / "media").exists() else []
    if not entries:
        return "clean", "nothing cached (nothing to trust)"
    for p in entries:  # other bytes, same size (from a quarter in: the container header stays)
        data = p.read_bytes()
        p.write_bytes(data[:len(data) // 4] + bytes(b ^ 0x5A for b in data[len(data) // 4:]))
    res, out = build(env, "cache2", "s3://lab/sample", ("epic",), extra)
    if bad := crashed(res, out):
        return bad, tail(res, out)
    if res.rc == 0 and shards(out) == reference(env, ("epic",))["shards"]:
        return "recovered", f"{len(entries)} damaged entries fetched again"
    return "silent", f"exit {res.rc}, rows differ after the cache entries were damaged"


@case("cache/entry-truncated", "cache")
def _cache_cut(env: Env) -> tuple[str, str]:
    cache = Path(tempfile.mkdtemp(dir=env.work))
    extra = {"SCR_FT_CACHE_DIR": str(cache)}
    build(env, "cache3", "s3://lab/sample", ("epic",), extra)
    for p in (cache / "media").iterdir() if (cache / "media").exists() else []:
        p.write_bytes(p.read_bytes()[:1000])
    res, out = build(env, "cache4", "s3://lab/sample", ("epic",), extra)
    if bad := crashed(res, out):
        return bad, tail(res, out)
    if res.rc == 0 and shards(out) == reference(env, ("epic",))["shards"]:
        return "recovered", "short entries fetched again"
    return "silent", "rows differ"


# -- transient failures must not become permanent reasons


def _transient(match: str, sources, method: str = "*", code: int = 503, body: bytes = SLOWDOWN,
               times: int | None = None, s3: bool = True):
    def run(env: Env) -> tuple[str, str]:
        faults = env.s3_faults if s3 else env.http_faults
        faults.rules = [Rule(match, "status", method=method, code=code, body=body, times=times)]
        root = "s3://lab/sample" if s3 else env.http
        extra = {"AWS_ENDPOINT_URL": env.s3_proxy, "SCR_FT_REMOTE_RETRIES": "3"}
        name = "tr-" + hashlib.md5(f"{match}{method}{code}{times}{s3}".encode()).hexdigest()[:8]
        try:
            return expect_identical(env, name, root, sources, extra_env=extra)
        finally:
            faults.reset()

    return run


case("transient/s3-head-503-slowdown-video", "transient")(
    _transient("P01_01.MP4", ("epic",), "HEAD", 503))
case("transient/s3-head-500-video", "transient")(
    _transient("P01_01.MP4", ("epic",), "HEAD", 500, INTERNAL))
case("transient/s3-get-503-twice", "transient")(
    _transient("P01_01.MP4", ("epic",), "GET", 503, times=2))
case("transient/s3-head-503-once", "transient")(
    _transient("1003.webm", ("ssv2",), "HEAD", 503, times=1))
case("transient/http-head-500-video", "transient")(
    _transient("P01_01.MP4", ("epic",), "HEAD", 500, b"", s3=False))
case("transient/http-get-429", "transient")(
    _transient("1001.webm", ("ssv2",), "GET", 429, b"", s3=False))
case("transient/http-bridge-lang-500", "transient")(
    _transient("traj1/lang.txt", ("bridge",), "GET", 500, b"", s3=False))
case("transient/s3-bridge-lang-503", "transient")(
    _transient("traj2/lang.txt", ("bridge",), "*", 503))
case("transient/http-bridge-jpeg-503", "transient")(
    _transient("traj0/images0/im_1.jpg", ("bridge",), "GET", 503, b"", s3=False))
case("transient/s3-tar-head-503", "transient")(
    _transient("P02_101.tar", ("epic",), "HEAD", 503))
case("transient/http-annotations-500-once", "transient")(
    _transient("EPIC_100_train.csv", ("epic",), "GET", 500, b"", times=1, s3=False))


@case("missing/s3-video-deleted", "transient")
def _deleted(env: Env) -> tuple[str, str]:
    env.s3_faults.rules = [Rule("P01_01.MP4", "status", code=404,
                                body=b"<Error><Code>NoSuchKey</Code><Message>gone</Message></Error>")]
    try:
        return expect_reason(env, "deleted", "s3://lab/sample", ("epic",), {"missing_media"},
                             {"AWS_ENDPOINT_URL": env.s3_proxy})
    finally:
        env.s3_faults.reset()


@case("missing/http-annotations-404", "transient")
def _ann404(env: Env) -> tuple[str, str]:
    env.http_faults.rules = [Rule("train.json", "status", code=404)]
    try:
        res, _ = build(env, "ann404", env.http, ("ssv2",))
        return expect_error(res, ("train.json",))
    finally:
        env.http_faults.reset()


@case("missing/http-annotations-500-always", "transient")
def _ann500(env: Env) -> tuple[str, str]:
    env.http_faults.rules = [Rule("EPIC_100_train.csv", "status", code=500)]
    try:
        res, _ = build(env, "ann500", env.http, ("epic",), {"SCR_FT_REMOTE_RETRIES": "2"})
        return expect_error(res, ("EPIC_100_train.csv",))
    finally:
        env.http_faults.reset()


# -- listings


def _listing(match: str, s3: bool, code: int = 500, times: int | None = None):
    def run(env: Env) -> tuple[str, str]:
        faults = env.s3_faults if s3 else env.http_faults
        faults.rules = [Rule(match, "status", method="GET", code=code, times=times,
                             body=INTERNAL if s3 else b"")]
        root = "s3://lab/sample" if s3 else env.http
        extra = {"AWS_ENDPOINT_URL": env.s3_proxy, "SCR_FT_REMOTE_RETRIES": "3"}
        name = "ls-" + hashlib.md5(f"{match}{s3}{times}".encode()).hexdigest()[:8]
        try:
            res, out = build(env, name, root, ("bridge",), extra)
        finally:
            faults.reset()
        if bad := crashed(res, out):
            return bad, tail(res, out)
        ref = reference(env, ("bridge",))
        if res.rc == 0 and shards(out) == ref["shards"]:
            return ("recovered" if times else "silent"), "rows equal the local build"
        if res.rc == 2 and "error:" in res.err:
            return "clean", next(x for x in res.err.splitlines() if x.startswith("error:"))[:160]
        if res.rc == 0 and {e["reason"] for e in errors(out)} <= {"remote_read", "no_language"} and \
                "remote_read" in {e["reason"] for e in errors(out)}:
            return "clean", "listing failure recorded as remote_read"
        return "silent", f"exit {res.rc} with {_rows(out)} rows (the local build has more)"

    return run


case("listing/http-bridge-root-500", "listing")(_listing("/bridge/raw/toykitchen1/", False))
case("listing/http-bridge-traj-group-500", "listing")(_listing("/traj_group0/", False))
case("listing/s3-list-500", "listing")(_listing("/lab", True))
case("listing/s3-list-503-once", "listing")(_listing("/lab", True, 503, times=1))


# -- protocol quirks


def _quirk(match: str, action: str, sources, s3: bool, method: str = "GET"):
    def run(env: Env) -> tuple[str, str]:
        faults = env.s3_faults if s3 else env.http_faults
        faults.rules = [Rule(match, action, method=method)]
        root = "s3://lab/sample" if s3 else env.http
        name = "q-" + hashlib.md5(f"{match}{action}{s3}{method}".encode()).hexdigest()[:8]
        try:
            return expect_identical(env, name, root, sources, faulted=False,
                                    extra_env={"AWS_ENDPOINT_URL": env.s3_proxy, "SCR_FT_REMOTE_RETRIES": "2"})
        finally:
            faults.reset()

    return run


case("protocol/http-no-content-length-get", "protocol")(_quirk("1004.webm", "no_length", ("ssv2",), False))
case("protocol/http-no-content-length-head", "protocol")(
    _quirk("P01_01.MP4", "no_length", ("epic",), False, "HEAD"))
case("protocol/http-no-range-support", "protocol")(_quirk("P02_101.tar", "norange", ("epic",), False))
case("protocol/s3-no-content-length-get", "protocol")(_quirk("P01_01.MP4", "no_length", ("epic",), True))


# -- waits


def _wait(match: str, action: str, sources, method: str = "GET", workers: int = 0, s3: bool = False):
    def run(env: Env) -> tuple[str, str]:
        faults = env.s3_faults if s3 else env.http_faults
        faults.rules = [Rule(match, action, method=method)]
        root = "s3://lab/sample" if s3 else env.http
        name = "w-" + hashlib.md5(f"{match}{action}{method}{workers}{s3}".encode()).hexdigest()[:8]
        out = env.work / f"out-{name}"
        shutil.rmtree(out, ignore_errors=True)
        path = write_recipe(env, name, env.recipe(root, sources, clip_timeout_s=15))
        extra = {"AWS_ENDPOINT_URL": env.s3_proxy, "SCR_FT_REMOTE_RETRIES": "2", "SCR_FT_REMOTE_TIMEOUT_S": "4"}
        try:
            res = scr_ft(env, ["build-dataset", path, "--out", out, "--workers", str(workers), "--quiet"], extra)
        finally:
            faults.reset()
        if bad := crashed(res, out):
            return bad, tail(res, out)
        reasons = {e["reason"] for e in errors(out)}
        line = next((x for x in res.err.splitlines() if x.startswith("error:")), "")
        if reasons & {"remote_read", "timeout"} or (res.rc == 2 and line):
            return "clean", f"bounded: {sorted(reasons) or line[:120]} in {res.seconds:.0f} s"
        return "silent", f"exit {res.rc}, reasons {sorted(reasons)}"

    return run


case("wait/http-trickled-headers-video-inline", "wait")(_wait("P01_01.MP4", "trickle", ("epic",), "GET"))
case("wait/http-trickled-headers-head-planning", "wait")(_wait("1001.webm", "trickle", ("ssv2",), "HEAD"))
case("wait/http-trickled-annotations-planning", "wait")(_wait("train.json", "trickle", ("ssv2",), "GET"))
case("wait/http-blackhole-video-inline", "wait")(_wait("1002.webm", "blackhole", ("ssv2",), "GET"))
case("wait/http-slow-body-inline", "wait")(_wait("P01_01.MP4", "slow_body", ("epic",), "GET"))
case("wait/s3-blackhole-get-inline", "wait")(_wait("P01_01.MP4", "blackhole", ("epic",), "GET", s3=True))
case("wait/http-blackhole-video-worker", "wait")(_wait("1003.webm", "blackhole", ("ssv2",), "GET", workers=1))


# -- size bounds read from the first bytes


def _huge_jpeg(env: Env, folder: Path) -> None:
    """traj0's middle frames (im_8 ... im_15, where the sampler looks) replaced by JPEGs whose
    header claims 30000 x 30000, each padded to 4 MiB."""
    for k in range(8, 16):
        _claim(folder / f"bridge/raw/toykitchen1/2023-05-01_10-00-00/raw/traj_group0/traj0/images0/im_{k}.jpg")


def _claim(jpg: Path) -> None:
    data = bytearray(jpg.read_bytes())
    i = 2
    while i < len(data):
        marker, length = data[i + 1], int.from_bytes(data[i + 2:i + 4], "big")
        if marker in (0xC0, 0xC1, 0xC2):
            data[i + 5:i + 9] = (30000).to_bytes(2, "big") + (30000).to_bytes(2, "big")
            break
        i += 2 + length
    jpg.write_bytes(bytes(data) + b"\0" * (4 << 20))


def _huge_case(s3: bool):
    def run(env: Env) -> tuple[str, str]:
        name = f"huge-{int(s3)}"
        root = env.data.parent / "cases" / name
        if not root.exists():
            shutil.copytree(env.data, root)
            _huge_jpeg(env, root)
        if s3:
            _upload(env, root / "bridge", f"cases/{name}/bridge")
        base = f"s3://lab/cases/{name}" if s3 else f"{env.served}/cases/{name}"
        faults = env.s3_faults if s3 else env.http_faults
        faults.reset()
        res, out = build(env, name, base, ("bridge",), {"AWS_ENDPOINT_URL": env.s3_proxy})
        if bad := crashed(res, out):
            return bad, tail(res, out)
        sent = sum(n for p, n in faults.sent.items() if "traj0/images0/im_" in p)
        reasons = {e["reason"] for e in errors(out)}
        if sent > (2 << 20):
            return "silent", f"{sent / 2**20:.0f} MiB fetched before the size bound ({sorted(reasons)})"
        if reasons - {"no_language"}:
            return "clean", f"refused after {sent} bytes: {sorted(reasons)}"
        return "silent", "no refusal"

    return run


case("bounds/http-jpeg-claims-30000x30000", "bounds")(_huge_case(False))
case("bounds/s3-jpeg-claims-30000x30000", "bounds")(_huge_case(True))


# -- settings from the environment


def _setting(var: str, value: str | Callable[[Env], str]):
    def run(env: Env) -> tuple[str, str]:
        v = value(env) if callable(value) else value
        res, _ = build(env, "set-" + hashlib.md5(f"{var}{v}".encode()).hexdigest()[:8], "s3://lab/sample",
                       ("epic",), {var: v})
        return expect_error(res, (var,))

    return run


def _a_file(env: Env) -> str:
    p = env.work / "a-file"
    p.write_text("x")
    return str(p)


for _var, _val in [("SCR_FT_CACHE_GB", "abc"), ("SCR_FT_CACHE_GB", "nan"), ("SCR_FT_CACHE_GB", "-1"),
                   ("SCR_FT_CACHE_DIR", _a_file), ("SCR_FT_CACHE_DIR", "/dev/null/cache"),
                   ("SCR_FT_REMOTE_RETRIES", "abc"), ("SCR_FT_REMOTE_RETRIES", "0")]:
    case(f"settings/{_var}={_val if isinstance(_val, str) else 'a-file'}", "settings")(_setting(_var, _val))


@case("settings/endpoint-unreachable", "settings")
def _unreachable(env: Env) -> tuple[str, str]:
    res, _ = build(env, "unreach", "s3://lab/sample", ("epic",),
                   {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{free_port()}", "SCR_FT_REMOTE_RETRIES": "2"})
    return expect_error(res, ("EPIC_100_train.csv",))


# -- outputs and inspect


@case("output/out-s3-rejected-credentials", "output")
def _out_denied(env: Env) -> tuple[str, str]:
    env.s3_faults.rules = [Rule("/out/", "status", code=403, body=DENIED)]
    recipe = write_recipe(env, "outdenied", env.recipe(str(env.data), ("ssv2",)))
    try:
        res = scr_ft(env, ["build-dataset", recipe, "--out", "s3://lab/out/m", "--workers", "0", "--quiet"],
                     {"AWS_ENDPOINT_URL": env.s3_proxy})
    finally:
        env.s3_faults.reset()
    return expect_error(res)


@case("output/out-http", "output")
def _out_http(env: Env) -> tuple[str, str]:
    recipe = write_recipe(env, "outhttp", env.recipe(str(env.data), ("ssv2",)))
    return expect_error(scr_ft(env, ["build-dataset", recipe, "--out", f"{env.http}/m", "--workers", "0",
                                     "--quiet"]))


def _remote_manifest(env: Env) -> str:
    if "manifest" not in env.refs:
        out = env.work / "m-up"
        recipe = write_recipe(env, "mup", env.recipe(str(env.data), ("ssv2",)))
        scr_ft(env, ["build-dataset", recipe, "--out", out, "--workers", "0", "--quiet"])
        _upload(env, out, "manifests/m")
        env.refs["manifest"] = {"local": out}
    return "s3://lab/manifests/m"


@case("inspect/s3-manifest-writes-under-cwd", "output")
def _inspect_cwd(env: Env) -> tuple[str, str]:
    url = _remote_manifest(env)
    cwd = Path(tempfile.mkdtemp(dir=env.work))
    res = scr_ft(env, ["inspect", url], cwd=cwd)
    if bad := crashed(res):
        return bad, tail(res)
    strays = [p.name for p in cwd.iterdir()]
    if any(":" in s for s in strays):
        return "silent", f"wrote under the working directory: {strays}"
    return "clean", f"exit {res.rc}, working directory holds {strays}"


@case("inspect/http-manifest-without-range", "output")
def _inspect_norange(env: Env) -> tuple[str, str]:
    _remote_manifest(env)
    local = env.refs["manifest"]["local"]
    served = env.data.parent / "cases" / "manifest"
    if not served.exists():
        shutil.copytree(local, served)
    env.http_faults.rules = [Rule("/cases/manifest/", "norange")]
    try:
        res = scr_ft(env, ["inspect", f"{env.served}/cases/manifest", "--out", env.work / "insp"])
    finally:
        env.http_faults.reset()
    if bad := crashed(res):
        return bad, tail(res)
    return ("clean", "inspected") if res.rc == 0 else expect_error(res)


# -- licences


@case("licence/manifest-counts-edited", "licence")
def _licence_counts(env: Env) -> tuple[str, str]:
    _remote_manifest(env)
    m = env.work / "m-edited"
    shutil.rmtree(m, ignore_errors=True)
    shutil.copytree(env.refs["manifest"]["local"], m)
    summary = json.loads((m / "manifest.json").read_text())
    text = json.dumps(summary)
    for lic in ("LicenseRef-Something-Something-v2",):
        text = text.replace(f'"{lic}"', '"CC-BY-4.0"')
    (m / "manifest.json").write_text(text)
    res = scr_ft(env, ["inspect", m, "--verify", "--out", env.work / "insp2"])
    if bad := crashed(res):
        return bad, tail(res)
    if res.rc != 0:
        return "clean", next((x for x in res.err.splitlines() if "licen" in x.lower()), res.err.strip()[-120:])[:160]
    return "silent", "inspect --verify passed a manifest.json whose licence counts disagree with the shards"


def _licence_case(value: str, want_refused: bool):
    def run(env: Env) -> tuple[str, str]:
        recipe = env.recipe(str(env.data), ("ssv2",))
        recipe["sources"][0]["license"] = value
        res, out = build(env, "lic-" + hashlib.md5(value.encode()).hexdigest()[:8], "", ("ssv2",), recipe=recipe)
        if want_refused:
            return expect_error(res, ("license",))
        if bad := crashed(res, out):
            return bad, tail(res, out)
        return ("clean", "accepted") if res.rc == 0 else ("silent", f"refused: {res.err.strip()[-120:]}")

    return run


case("licence/recipe-licence-with-newline", "licence")(_licence_case("CC-BY-4.0\nbase_model: evil", True))
case("licence/recipe-licence-free-text-nc", "licence")(_licence_case("CC BY-NC 4.0", True))
case("licence/recipe-licence-spdx-ok", "licence")(_licence_case("CC-BY-NC-SA-4.0", False))


# ---------------------------------------------------------------- main


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-k", default="", help="only cases whose name contains this")
    ap.add_argument("--code", help="a checkout whose scr_ft the cases run (default: this one)")
    ap.add_argument("--json", help="write the verdicts here")
    ap.add_argument("-v", action="store_true", help="print the stderr of every case not clean or recovered")
    args = ap.parse_args()
    from scr_ft.sample_data import make_sample_data
    from tests.remote_servers import s3_server

    work = Path(tempfile.mkdtemp(prefix="remote-faults-"))
    served = work / "served"
    data = served / "data"
    make_sample_data(data)
    (served / "cases").mkdir()
    os.environ.update(AWS_ACCESS_KEY_ID="testing", AWS_SECRET_ACCESS_KEY="testing", AWS_DEFAULT_REGION="us-east-1")
    verdicts: list[dict] = []
    with s3_server() as s3_url:
        os.environ["AWS_ENDPOINT_URL"] = s3_url
        import boto3

        boto3.client("s3", endpoint_url=s3_url).create_bucket(Bucket="lab")
        _upload(SimpleNamespace(s3_direct=s3_url), data, "sample")
        http_faults, s3_faults = Faults(), Faults()
        versions: dict[str, bytes] = {}

        def on_rewrite(path: str) -> None:
            key = path.lstrip("/").removeprefix("lab/")
            s3 = boto3.client("s3", endpoint_url=s3_url)
            body = s3.get_object(Bucket="lab", Key=key)["Body"].read()
            s3.put_object(Bucket="lab", Key=key, Body=_flip(body))

        host, port = s3_url.removeprefix("http://").split(":")
        hserver, http_url = serve(FileHandler, faults=http_faults, versions=versions, root=str(served))
        pserver, proxy_url = serve(ProxyHandler, faults=s3_faults, upstream=(host, int(port)),
                                   on_rewrite=staticmethod(on_rewrite))
        env = Env(work=work, data=data, http=f"{http_url}/data", served=http_url, versions=versions,
                  s3_direct=s3_url, s3_proxy=proxy_url, http_faults=http_faults, s3_faults=s3_faults,
                  code=args.code)
        for c in CASES:
            if args.k not in c.name:
                continue
            t0 = time.monotonic()
            RUNS.clear()
            try:
                verdict, why = c.run(env)
            except Exception as e:  # noqa: BLE001 - a bench bug, not scr-ft's: shown as such
                verdict, why = "bench-error", f"{type(e).__name__}: {e}"
            http_faults.reset()
            s3_faults.reset()
            verdicts.append({"case": c.name, "class": c.klass, "verdict": verdict, "why": why,
                             "seconds": round(time.monotonic() - t0, 1)})
            print(f"{verdict:10s} {c.name:55s} {time.monotonic() - t0:5.1f} s  {why}", flush=True)
            if args.v and verdict not in ("clean", "recovered"):
                for run in RUNS:
                    print(f"    --- exit {run.rc}, stderr:\n" + "\n".join("    " + x for x in run.err[-6000:].splitlines()))
        hserver.shutdown()
        pserver.shutdown()
    totals: dict[str, int] = {}
    for v in verdicts:
        totals[v["verdict"]] = totals.get(v["verdict"], 0) + 1
    order = ["clean", "recovered", "crash", "hang", "silent", "bench-error"]
    print(f"\n{len(verdicts)} cases: " + ", ".join(f"{totals.get(k, 0)} {k}" for k in order if k in totals or
                                                   k != "bench-error"))
    print(f"load average: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"cases": verdicts, "totals": totals}, indent=2) + "\n")
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
