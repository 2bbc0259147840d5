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

from scr_ft import fs, settings
from tests.conftest import cli, demo_recipe_dict, load_script, write_recipe

faults_bench = load_script("bench/remote_faults.py")


@pytest.fixture
def faulty(sample_root, monkeypatch, tmp_path):
    """(base URL of the sample data over http, its fault rules); a fresh media cache."""
    rules = faults_bench.Faults()
    server, url = faults_bench.serve(faults_bench.FileHandler, faults=rules, versions={}, root=str(sample_root))
    monkeypatch.setenv(settings.CACHE_DIR_ENV, str(tmp_path / "cache"))
    monkeypatch.setenv("SCR_FT_REMOTE_RETRIES", "1")
    fs.forget_filesystems()
    yield url, rules
    server.shutdown()
    fs.forget_filesystems()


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
        fs.forget_filesystems()


def _epic_only(root: Path, url: str) -> dict:
    return _recipe(root, url, ("epic_kitchens_100",))


@pytest.mark.parametrize("rel", ["%2e%2e/outside/P01/videos/P01_01.MP4", "%2E%2E/x", "..%2foutside%2fx",
                                 "%252e%252e/x", "P01/videos/P01_01.MP4?", "P01/x#frag", "P01\\..\\..\\x",
                                 "P01%5c..%5c..%5cx", "P01%00/x", "%2fetc/passwd"])
def test_a_path_from_data_is_checked_after_every_decoding(rel):
    from scr_ft.fs import PathEscape, inside

    for root in ("http://127.0.0.1:9/data/EPIC-KITCHENS", "s3://lab/sample/EPIC-KITCHENS"):
        with pytest.raises(PathEscape):
            inside(root, rel)
    assert inside("s3://lab/x", "P01/a%20b.jpg") == "s3://lab/x/P01/a%20b.jpg"  # an escape that stays inside


def test_a_percent_encoded_escape_reads_nothing_outside_the_root(sample_copy, tmp_path, monkeypatch):
    planted = sample_copy / "outside" / "P01" / "videos"
    planted.mkdir(parents=True)
    (planted / "P01_01.MP4").write_bytes((sample_copy / "EPIC-KITCHENS/P01/videos/P01_01.MP4").read_bytes())
    csv = sample_copy / "EPIC_100_train.csv"
    csv.write_text(csv.read_text().replace(",P01,P01_01,", ",%2e%2e/outside/P01,P01_01,"))
    rules = faults_bench.Faults()
    server, url = faults_bench.serve(faults_bench.FileHandler, faults=rules, versions={}, root=str(sample_copy))
    monkeypatch.setenv(settings.CACHE_DIR_ENV, str(tmp_path / "cache"))
    try:
        out = tmp_path / "m"
        recipe = write_recipe(tmp_path / "r.yaml", _epic_only(sample_copy, url))
        assert cli(["build-dataset", recipe, "--out", out, "--workers", "0", "--quiet"]) == 0
    finally:
        server.shutdown()
    escaped = [e for e in _errors(out) if e["reason"] == "path_escape"]
    assert len(escaped) == 4  # the CSV's four P01_01 narrations
    sent = [p for p in rules.sent if "outside" in p]
    assert sent == [], sent  # not one byte of the planted file was served


def test_an_object_rewritten_while_the_build_reads_it_fails_as_remote_changed(sample_root, faulty, tmp_path,
                                                                             capfd):
    url, rules = faulty
    # the video changes (same size, new ETag) after its first GET: its later reads are another version
    rules.rules = [faults_bench.Rule("P01_01.MP4", "rewrite", method="GET", after=1, times=1)]
    out = tmp_path / "m"
    recipe = write_recipe(tmp_path / "r.yaml", _epic_only(sample_root, url))
    assert cli(["build-dataset", recipe, "--out", out, "--workers", "0", "--quiet"]) == 0
    err = capfd.readouterr().err
    assert "Traceback" not in err and "exception being dropped" not in err, err[-3000:]  # one row, no noise
    changed = [e for e in _errors(out) if e["reason"] == "remote_changed"]
    assert changed and all("P01_01.MP4" in e["detail"] for e in changed)
    from scr_ft.manifest import Manifest

    rows = list(Manifest(out).rows(["clip_id"]))
    assert {r["clip_id"] for r in rows}.isdisjoint({e["clip_id"] for e in changed})


def test_a_damaged_cache_entry_is_fetched_again(sample_root, faulty, tmp_path):
    from scr_ft.fs import MediaCache, info

    url, _ = faulty
    video = f"{url}/EPIC-KITCHENS/P01/videos/P01_01.MP4"
    expected = (sample_root / "EPIC-KITCHENS/P01/videos/P01_01.MP4").read_bytes()
    cache = MediaCache(tmp_path / "c")
    entry = cache.fetch(video, info(video))
    assert entry.read_bytes() == expected
    entry.write_bytes(expected[:1000] + bytes(b ^ 0xFF for b in expected[1000:]))  # other bytes, same size
    again = cache.fetch(video, info(video))
    assert again == entry and again.read_bytes() == expected


@pytest.mark.parametrize(("code", "reason"), [(503, "remote_read"), (500, "remote_read"), (429, "remote_read"),
                                              (404, "missing_media")])
def test_a_failing_lookup_is_transient_and_only_a_404_is_missing(sample_root, faulty, tmp_path, code, reason):
    url, rules = faulty
    rules.rules = [faults_bench.Rule("P01_01.MP4", "status", code=code)]
    out = tmp_path / "m"
    recipe = write_recipe(tmp_path / "r.yaml", _epic_only(sample_root, url))
    assert cli(["build-dataset", recipe, "--out", out, "--workers", "0", "--quiet"]) == 0
    p01 = [e for e in _errors(out) if e["clip_id"].startswith("P01_01")]
    assert len(p01) == 4 and {e["reason"] for e in p01} == {reason}, p01


def test_a_listing_that_fails_is_an_error_not_a_smaller_dataset(sample_root, faulty, tmp_path, capsys):
    url, rules = faulty
    rules.rules = [faults_bench.Rule("/bridge/raw/toykitchen1/", "status", method="GET", code=500, times=None)]
    out = tmp_path / "m"
    recipe = write_recipe(tmp_path / "r.yaml", _recipe(sample_root, url, ("bridge_v2",)))
    code = cli(["build-dataset", recipe, "--out", out, "--workers", "0", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "planning stopped, a remote read failed" in err, err


def test_a_stalled_server_cannot_hold_an_inline_build(sample_root, faulty, tmp_path):
    """Headers trickled one byte a second: each request has a bound, so the clip ends as
    remote_read instead of the build waiting (run in a child process, so that a regression is a
    failed test, not a hung suite)."""
    import os
    import subprocess
    import sys

    url, rules = faulty
    rules.rules = [faults_bench.Rule("1001.webm", "trickle", method="GET")]
    out = tmp_path / "m"
    recipe = write_recipe(tmp_path / "r.yaml", _recipe(sample_root, url, ("ssv2",)))
    env = {**os.environ, "SCR_FT_REMOTE_TIMEOUT_S": "1", "SCR_FT_REMOTE_RETRIES": "1"}
    proc = subprocess.run([sys.executable, "-m", "scr_ft.cli", "build-dataset", str(recipe), "--out", str(out),
                           "--workers", "0", "--quiet"], env=env, capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    failed = [e for e in _errors(out) if e["clip_id"] == "1001"]
    assert [e["reason"] for e in failed] == ["remote_read"]


def test_a_jpeg_claiming_a_huge_size_is_refused_from_its_first_bytes(sample_copy, tmp_path, monkeypatch):
    """A frame whose header claims 30000 x 30000 (each file padded to 4 MiB) is refused as
    image_too_large after its first bytes, not after its whole body was fetched."""
    traj = sample_copy / "bridge/raw/toykitchen1/2023-05-01_10-00-00/raw/traj_group0/traj0/images0"
    for k in range(8, 16):  # the frames the sampler reads
        faults_bench._claim(traj / f"im_{k}.jpg")
    rules = faults_bench.Faults()
    server, url = faults_bench.serve(faults_bench.FileHandler, faults=rules, versions={}, root=str(sample_copy))
    monkeypatch.setenv(settings.CACHE_DIR_ENV, str(tmp_path / "cache"))
    fs.forget_filesystems()
    try:
        out = tmp_path / "m"
        recipe = write_recipe(tmp_path / "r.yaml", _recipe(sample_copy, url, ("bridge_v2",)))
        assert cli(["build-dataset", recipe, "--out", out, "--workers", "0", "--quiet"]) == 0
    finally:
        server.shutdown()
        fs.forget_filesystems()
    refused = [e for e in _errors(out) if e["reason"] == "image_too_large"]
    assert refused and all("30000x30000" in e["detail"] for e in refused), _errors(out)
    sent = sum(n for p, n in rules.sent.items() if "traj0/images0/im_" in p)
    assert 0 < sent < (4 << 20), sent  # less than one padded file's body


def test_a_frame_tar_rewritten_after_its_first_read_gives_rows_of_one_version_and_the_build_exits(
        sample_root, faulty, tmp_path):
    """The tar changes after its first GET: the rows are those of the version read (every range
    of it carries If-Match, so a later range of the other version would be refused), and the
    process ends: the tar's unclosed file object asks nothing of the store at exit (it waited
    forever on a client whose event loop was gone). In a child process, so a regression is a
    failed test, not a hung suite."""
    import os
    import subprocess
    import sys

    url, rules = faulty
    recipe = write_recipe(tmp_path / "r.yaml", _epic_only(sample_root, url))
    assert cli(["build-dataset", recipe, "--out", tmp_path / "plain", "--workers", "0", "--quiet"]) == 0
    rules.rules = [faults_bench.Rule("P02_101.tar", "rewrite", method="GET", after=1, times=1)]
    out = tmp_path / "m"
    proc = subprocess.run([sys.executable, "-m", "scr_ft.cli", "build-dataset", str(recipe), "--out", str(out),
                           "--workers", "0", "--quiet"], env=dict(os.environ), capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert any("P02_101.tar" in p for p in rules.sent)
    changed = [e for e in _errors(out) if e["reason"] == "remote_changed"]
    if changed:  # a range came after the rewrite: refused, and only the tar's clips lost
        assert all("P02_101.tar" in e["detail"] for e in changed), changed
    else:  # every byte came before it: the same rows as without it
        for shard in sorted((tmp_path / "plain" / "shards").iterdir()):
            assert (out / "shards" / shard.name).read_bytes() == shard.read_bytes(), shard.name


def test_resume_refuses_to_mix_versions_of_a_remote_file(sample_root, faulty, tmp_path, capsys):
    """Shards record the versions of the remote files they were built from (and manifest.json
    lists them); a --resume after one of those files changed is refused, naming it."""
    url, rules = faulty
    rules.rules = [faults_bench.Rule("P03_03", "status", code=503)]  # P03's frames fail: a shard to resume
    out = tmp_path / "m"
    data = _epic_only(sample_root, url)
    data["clips_per_shard"] = 4
    recipe = write_recipe(tmp_path / "r.yaml", data)
    assert cli(["build-dataset", recipe, "--out", out, "--workers", "0", "--quiet"]) == 0
    video = f"{url}/EPIC-KITCHENS/P01/videos/P01_01.MP4"
    recorded = json.loads((out / "manifest.json").read_text())["source_versions"]
    assert video in recorded and recorded[video][0] == (sample_root / "EPIC-KITCHENS/P01/videos/P01_01.MP4").stat().st_size
    rules.rules = [faults_bench.Rule("P01_01.MP4", "rewrite", method="*", times=1)]  # another version from now on
    capsys.readouterr()
    assert cli(["build-dataset", recipe, "--out", out, "--workers", "0", "--quiet", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "P01_01.MP4 changed since the finished shards read it" in err, err


def test_a_video_the_store_stalls_on_fails_its_clips_without_each_waiting_its_deadline(sample_root, faulty, tmp_path):
    """Headers trickled for every GET of a video shared by 4 clips, inline: a request never
    outlasts the clip's deadline, and once the store failed the file, the shard's other clips of
    it fail at once as remote_read (which --resume retries) instead of each waiting it out."""
    import os
    import subprocess
    import sys

    url, rules = faulty
    rules.rules = [faults_bench.Rule("P01_01.MP4", "trickle", method="GET")]
    out = tmp_path / "m"
    data = _epic_only(sample_root, url)
    data["clip_timeout_s"], data["clips_per_shard"] = 6, 8  # the 4 clips in one shard
    recipe = write_recipe(tmp_path / "r.yaml", data)
    env = {**os.environ, "SCR_FT_REMOTE_TIMEOUT_S": "30", "SCR_FT_REMOTE_RETRIES": "2"}
    proc = subprocess.run([sys.executable, "-m", "scr_ft.cli", "build-dataset", str(recipe), "--out", str(out),
                           "--workers", "0", "--quiet"], env=env, capture_output=True, text=True, timeout=120,
                          check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    p01 = sorted((e for e in _errors(out) if e["clip_id"].startswith("P01_01")), key=lambda e: e["clip_id"])
    assert len(p01) == 4 and {e["reason"] for e in p01} == {"remote_read"}, p01
    assert sum("not asked again in this shard" in e["detail"] for e in p01) == 3, [e["detail"] for e in p01]
