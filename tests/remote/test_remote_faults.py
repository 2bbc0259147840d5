"""Remote stores that misbehave (bench/remote_faults.py's servers on 127.0.0.1): each failure is
named for what it is, and no build ends in a traceback or in a smaller dataset than the data."""

from __future__ import annotations

import http.server
import json
import threading
from pathlib import Path

import pyarrow.parquet as pq
import pytest

pytest.importorskip("aiohttp")

from scr_ft import remote
from tests.conftest import cli, demo_recipe_dict, load_script, write_recipe

faults_bench = load_script("bench/remote_faults.py")


@pytest.fixture
def faulty(sample_root, monkeypatch, tmp_path):
    """(base URL of the sample data over http, its fault rules); a fresh media cache."""
    rules = faults_bench.Faults()
    server, url = faults_bench.serve(faults_bench.FileHandler, faults=rules, versions={}, root=str(sample_root))
    monkeypatch.setenv(remote.CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.setenv("SCR_FT_REMOTE_RETRIES", "1")
    remote.forget_filesystems()
    yield url, rules
    server.shutdown()
    remote.forget_filesystems()


def _recipe(root: Path, url: str, kinds: tuple[str, ...]) -> dict:
    data = json.loads(json.dumps(demo_recipe_dict(root)).replace(str(root), url))
    data["sources"] = [s for s in data["sources"] if s["kind"] in kinds]
    return data


def _errors(out: Path) -> list[dict]:
    return pq.read_table(out / "errors").to_pylist()


def test_a_lang_txt_that_answers_500_is_a_remote_read_failure(sample_root, faulty, tmp_path, capsys):
    url, rules = faulty
    rules.rules = [faults_bench.Rule("traj1/lang.txt", "status", method="GET", code=500)]
    out = tmp_path / "m"
    recipe = write_recipe(tmp_path / "r.yaml", _recipe(sample_root, url, ("bridge_v2",)))
    assert cli(["build-dataset", recipe, "--out", out, "--workers", "0", "--quiet"]) == 0
    by_clip = {e["clip_id"].rsplit("/", 1)[-1]: e for e in _errors(out)}
    assert by_clip["traj1"]["reason"] == "remote_read" and "500" in by_clip["traj1"]["detail"]
    assert by_clip["traj3"]["reason"] == "no_language"  # the one trajectory that really has none


def test_out_http_is_refused_before_anything_runs(sample_root, tmp_path, capsys):
    recipe = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root))
    assert cli(["build-dataset", recipe, "--out", "http://127.0.0.1:9/m", "--workers", "0", "--quiet"]) == 2
    assert "read-only" in capsys.readouterr().err


class _Denied(http.server.BaseHTTPRequestHandler):
    def _deny(self):
        body = (b"<Error><Code>InvalidAccessKeyId</Code><Message>The AWS Access Key Id you provided does not "
                b"exist in our records.</Message></Error>")
        self.send_response(403)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    do_GET = do_HEAD = do_PUT = do_POST = do_DELETE = _deny

    def log_message(self, *args):
        pass


def test_out_s3_with_rejected_credentials_is_one_error(sample_root, tmp_path, monkeypatch, capsys):
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Denied)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{server.server_address[1]}")
        monkeypatch.setenv("AWS_ACCESS_KEY_ID", "wrong")
        monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "wrong")
        monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
        recipe = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root))
        assert cli(["build-dataset", recipe, "--out", "s3://lab/out/m", "--workers", "0", "--quiet"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: --out s3://lab/out/m: cannot be used as the output folder"), err
    finally:
        server.shutdown()
        remote.forget_filesystems()
