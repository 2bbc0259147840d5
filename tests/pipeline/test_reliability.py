"""Crash safety of build-dataset: one writer per folder, kills at any point, transient failures,
leftovers, orphans, and inputs that must never vanish silently."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from scr_ft.config import load_recipe
from scr_ft.executors import LocalExecutor
from scr_ft.lock import HOST, FolderLock, LockHeld, die_with_parent, remove_leftovers
from scr_ft.manifest import Manifest
from scr_ft.pipeline import BuildError, build_dataset
from scr_ft.sample_data import EPIC_SAMPLE, epic_row, write_bridge_traj, write_epic_csv
from scr_ft.sources import SourceError
from tests.conftest import cli, demo_recipe_dict, write_recipe

REPO = Path(__file__).resolve().parents[2]
TRAJS = ("toykitchen1", "2023-05-01_10-00-00", "raw", "traj_group0")


def _bridge_recipe(root: Path, tmp: Path, name: str = "r.yaml", **top) -> Path:
    data = {"name": "bridge", "seed": 0, "clips_per_shard": 2, **top,
            "sources": [{"kind": "bridge_v2", "media": str(root / "bridge" / "raw")}]}
    return write_recipe(tmp / name, data)


BRIDGE_ROWS = 12  # the sample's Bridge trajectories, as the demo manifest holds them (tests/sources/test_sources.py)


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _hanging_traj(root: Path, name: str = "traj25") -> Path:
    traj = root / "bridge" / "raw" / Path(*TRAJS) / name
    (traj / "images0").mkdir(parents=True)
    (traj / "lang.txt").write_text("flip the pot\n")
    for k in range(12):
        os.mkfifo(traj / "images0" / f"im_{k}.jpg")  # opening blocks forever: a hung decoder
    return traj


def _wait_for(predicate, timeout: float = 120.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.2)
    return False


def _cli_subprocess(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "scr_ft.cli", *args], capture_output=True, text=True, cwd=REPO,
                          check=False, timeout=180)


# --- 1. one writer per folder ------------------------------------------------------------------

def test_second_build_into_a_busy_folder_exits_2_naming_the_holder(sample_copy, tmp_path):
    _hanging_traj(sample_copy)  # the first build stalls on it while holding the folder
    out = tmp_path / "m"
    first = subprocess.Popen([sys.executable, "-m", "scr_ft.cli", "build-dataset",
                              str(_bridge_recipe(sample_copy, tmp_path)), "--out", str(out), "--quiet"],
                             start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    try:
        assert _wait_for(lambda: (out / "build.json").is_file())
        other = _bridge_recipe(sample_copy, tmp_path, "other.yaml", seed=7)
        for extra in ([], ["--resume"], ["--overwrite"]):
            second = _cli_subprocess("build-dataset", str(other), "--out", str(out), "--quiet", *extra)
            assert second.returncode == 2, second.stderr
            assert f"pid {first.pid} on {HOST}" in second.stderr and "Traceback" not in second.stderr
        assert json.loads((out / "build.json").read_text())["seed"] == 0  # the first build's folder, untouched
    finally:
        os.killpg(first.pid, signal.SIGKILL)
        first.wait()


def test_a_lock_left_by_a_killed_build_is_taken_over(sample_root, tmp_path):
    out = tmp_path / "m"
    out.mkdir()
    dead = _dead_pid()
    (out / ".scr-ft.lock").write_text(json.dumps({"pid": dead, "host": HOST, "command": "scr-ft build-dataset"}))
    summary = build_dataset(load_recipe(_bridge_recipe(sample_root, tmp_path)), out, workers=0, progress=False)
    assert summary["total_rows"] == BRIDGE_ROWS
    assert json.loads((out / ".scr-ft.lock").read_text())["pid"] == os.getpid()


def test_slices_share_the_folder_but_not_a_slice(tmp_path):
    with FolderLock(tmp_path, "slice 0", shared=True), FolderLock(tmp_path, "slice 1", shared=True), \
            pytest.raises(LockHeld):
        FolderLock(tmp_path, "whole build").acquire()  # a whole build waits for no slice
    with FolderLock(tmp_path, "slice 0", name=".scr-ft.slice-0-of-2.lock"), \
            pytest.raises(LockHeld, match=f"pid {os.getpid()}"):
        FolderLock(tmp_path, "slice 0 again", name=".scr-ft.slice-0-of-2.lock").acquire()
    with FolderLock(tmp_path, "whole build"):  # every lock released: free again
        pass


def test_sliced_jobs_of_one_array_build_together(sample_root, tmp_path):
    recipe = load_recipe(_bridge_recipe(sample_root, tmp_path))
    out = tmp_path / "m"
    for i in range(2):
        assert build_dataset(recipe, out, LocalExecutor(0, job_index=i, num_jobs=2), progress=False) is None
    from scr_ft.pipeline import merge_manifests

    assert merge_manifests(out)["total_rows"] == build_dataset(recipe, tmp_path / "ref", workers=0,
                                                               progress=False)["total_rows"]


# --- 3. a kill while writing build.json ----------------------------------------------------------

@pytest.mark.parametrize("resume", [False, True])
def test_build_killed_while_writing_build_json_is_resumable(sample_root, tmp_path, resume):
    out = tmp_path / "m"
    out.mkdir()
    torn = out / f".build.json.tmp-{HOST}-{_dead_pid()}"
    torn.write_text('{"name": "bridge", "reci')  # what a kill -9 inside write_json_atomic leaves
    summary = build_dataset(load_recipe(_bridge_recipe(sample_root, tmp_path)), out, workers=0, resume=resume,
                            progress=False)
    assert summary["total_rows"] == BRIDGE_ROWS and not torn.exists()


# --- 4. transient failures are retried by --resume ----------------------------------------------

@pytest.mark.slow
def test_resume_retries_a_timed_out_clip_a_bounded_number_of_times(sample_copy, tmp_path):
    traj = _hanging_traj(sample_copy)
    recipe = load_recipe(_bridge_recipe(sample_copy, tmp_path, clip_timeout_s=2.0))
    out = tmp_path / "m"
    first = build_dataset(recipe, out, workers=1, progress=False)
    assert first["per_source"]["bridge_v2"]["failed"] == {"timeout": 1}
    for attempt in (2, 3):  # still hanging: each --resume tries again ...
        again = build_dataset(recipe, out, workers=1, resume=True, progress=False)
        assert again["per_source"]["bridge_v2"]["failed"] == {"timeout": 1}
        assert max(json.loads(p.read_text())["attempt"] for p in (out / "stats").glob("*.json")) == attempt
    shutil.rmtree(traj)
    write_bridge_traj(traj, 12, "flip the pot")
    kept = build_dataset(recipe, out, workers=1, resume=True, progress=False)
    assert kept["per_source"]["bridge_v2"]["failed"] == {"timeout": 1}  # ... until the bound: kept as failed
    fixed = build_dataset(recipe, out, workers=1, retry_failed=True, progress=False)
    assert fixed["per_source"]["bridge_v2"]["failed"] == {}


def test_resume_recovers_a_good_clip_lost_to_a_hang(sample_copy, tmp_path):
    traj = _hanging_traj(sample_copy)
    recipe = load_recipe(_bridge_recipe(sample_copy, tmp_path, clip_timeout_s=2.0))
    out = tmp_path / "m"
    assert build_dataset(recipe, out, workers=1, progress=False)["per_source"]["bridge_v2"]["failed"] == {"timeout": 1}
    shutil.rmtree(traj)
    write_bridge_traj(traj, 12, "flip the pot")  # the stall was the machine's (an NFS hiccup), not the clip's
    summary = build_dataset(recipe, out, workers=1, resume=True, progress=False)
    assert summary["per_source"]["bridge_v2"]["failed"] == {}
    assert any(r["clip_id"].endswith("traj25") for r in Manifest(out).rows(["clip_id"]))


def test_resume_recovers_a_good_clip_whose_worker_was_killed(sample_copy, tmp_path, monkeypatch):
    traj = sample_copy / "bridge" / "raw" / Path(*TRAJS) / "traj25"
    write_bridge_traj(traj, 12, "flip the pot")
    (traj / "KILL_WORKER").touch()
    hook = tmp_path / "hook"
    hook.mkdir()
    # in worker processes: dying (as by the OOM killer) when listing that clip's images
    (hook / "sitecustomize.py").write_text(
        "import os\n_listdir = os.listdir\n"
        "def listdir(path='.'):\n"
        "    if os.path.exists(os.path.join(os.path.dirname(str(path)), 'KILL_WORKER')):\n"
        "        os.kill(os.getpid(), 9)\n"
        "    return _listdir(path)\n"
        "os.listdir = listdir\n")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(hook), str(REPO), os.environ.get("PYTHONPATH", "")]))
    recipe = load_recipe(_bridge_recipe(sample_copy, tmp_path))
    out = tmp_path / "m"
    first = build_dataset(recipe, out, workers=1, progress=False)
    assert first["per_source"]["bridge_v2"]["failed"] == {"worker_crashed": 1}
    (traj / "KILL_WORKER").unlink()  # the memory pressure is gone
    summary = build_dataset(recipe, out, workers=1, resume=True, progress=False)
    assert summary["per_source"]["bridge_v2"]["failed"] == {}
    assert summary["per_source"]["bridge_v2"]["rows"] == first["per_source"]["bridge_v2"]["rows"] + 4


def test_watchdog_clock_starts_when_the_worker_is_ready(sample_root, tmp_path, monkeypatch):
    slow = tmp_path / "slow_start"
    slow.mkdir()
    # every new interpreter (so each spawned worker) takes 4 s to start, as on a loaded node
    (slow / "sitecustomize.py").write_text("import time\ntime.sleep(4)\n")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(slow), str(REPO), os.environ.get("PYTHONPATH", "")]))
    recipe = load_recipe(_bridge_recipe(sample_root, tmp_path, clip_timeout_s=2.0))
    summary = build_dataset(recipe, tmp_path / "m", workers=2, progress=False)
    assert summary["per_source"]["bridge_v2"]["failed"] == {}
    assert summary["total_failed_clips"] == 0


# --- 5. leftovers and orphans ---------------------------------------------------------------------

def test_leftovers_of_dead_writers_are_removed_on_the_next_run(sample_root, tmp_path):
    recipe = load_recipe(_bridge_recipe(sample_root, tmp_path))
    out = tmp_path / "m"
    build_dataset(recipe, out, workers=0, progress=False)
    dead = _dead_pid()
    leftovers = [out / f".recipe.yaml.tmp-{dead}", out / f".build.json.tmp-{HOST}-{dead}",
                 out / f".manifest.json.tmp-{HOST}-{dead}", out / "shards" / f".shard-00000.parquet.tmp-{dead}",
                 out / "stats" / f".shard-00000.json.tmp-otherhost-{dead}",
                 out / "errors" / f".shard-00000.parquet.tmp-{HOST}-{dead}",
                 out / "rejected" / f".shard-00000.parquet.tmp-{HOST}-{dead}"]
    for p in leftovers:
        p.write_bytes(b"partial")
    live = tmp_path / f".x.tmp-{HOST}-{os.getpid()}"
    live.write_bytes(b"mine")
    build_dataset(recipe, out, workers=0, resume=True, progress=False)
    assert [p for p in leftovers if p.exists()] == []
    assert remove_leftovers(tmp_path) == [] and live.exists()  # a live writer's file is never touched


def _children(pid: int) -> list[int]:
    kids = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids += [int(k) for k in (task / "children").read_text().split()]
    return kids


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads /proc to find the workers")
def test_workers_die_with_a_killed_build(sample_copy, tmp_path):
    _hanging_traj(sample_copy)
    _hanging_traj(sample_copy, "traj35")
    out = tmp_path / "m"
    proc = subprocess.Popen([sys.executable, "-m", "scr_ft.cli", "build-dataset", str(_bridge_recipe(sample_copy,
                             tmp_path)), "--out", str(out), "--quiet", "--workers", "2"], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        def workers():
            return [k for k in _children(proc.pid)
                    if "spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes().decode(errors="replace")]
        assert _wait_for(lambda: len(workers()) == 2 and (out / "build.json").is_file())
        kids = workers()
        time.sleep(2)  # into the hung clips
    finally:
        proc.kill()  # the main process only, as the OOM killer or `kill -9 PID` would
        proc.wait()
    assert _wait_for(lambda: not any(_alive(k) for k in kids), timeout=20)


@pytest.mark.parametrize("platform", ["linux", "darwin"])
def test_die_with_parent_on_linux_and_by_watching_the_parent(tmp_path, platform):
    if platform == "linux" and not sys.platform.startswith("linux"):
        pytest.skip("PR_SET_PDEATHSIG is Linux's")
    child = (f"import sys, time; sys.platform = {platform!r}; from scr_ft.lock import die_with_parent; "
             "die_with_parent(); time.sleep(120)")
    parent = ("import subprocess, sys, time; "
              f"p = subprocess.Popen([sys.executable, '-c', {child!r}]); print(p.pid, flush=True); time.sleep(120)")
    proc = subprocess.Popen([sys.executable, "-c", parent], stdout=subprocess.PIPE, text=True, cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    kid = int(proc.stdout.readline())
    time.sleep(1.5)  # the child is past die_with_parent
    proc.kill()
    proc.wait()
    assert _wait_for(lambda: not _alive(kid), timeout=15)
    assert callable(die_with_parent)


# --- 6. nothing silently lost or silently empty ---------------------------------------------------

def _epic_recipe(root: Path, tmp: Path) -> Path:
    data = demo_recipe_dict(root)
    data["sources"] = data["sources"][:1]
    return write_recipe(tmp / "epic.yaml", data)


def test_header_only_epic_csv_fails_the_build(sample_copy, tmp_path):
    write_epic_csv(sample_copy / "EPIC_100_train.csv", [])
    with pytest.raises(SourceError, match="EPIC_100_train.csv: the CSV has a header and no annotation rows"):
        build_dataset(load_recipe(_epic_recipe(sample_copy, tmp_path)), tmp_path / "m", workers=0, progress=False)
    assert cli(["build-dataset", str(_epic_recipe(sample_copy, tmp_path)), "--out", str(tmp_path / "m"),
                     "--quiet"]) == 2


def test_epic_csv_with_a_utf8_bom_is_read(sample_copy, tmp_path):
    csv_path = sample_copy / "EPIC_100_train.csv"
    write_epic_csv(csv_path, [epic_row(*r) for r in EPIC_SAMPLE])
    plain = build_dataset(load_recipe(_epic_recipe(sample_copy, tmp_path)), tmp_path / "plain", workers=0,
                          progress=False)
    csv_path.write_bytes(b"\xef\xbb\xbf" + csv_path.read_bytes())  # as Excel saves it
    bom = build_dataset(load_recipe(_epic_recipe(sample_copy, tmp_path)), tmp_path / "bom", workers=0,
                        progress=False)
    assert bom["total_rows"] == plain["total_rows"] > 0  # the same rows, byte for byte
    assert [s["sha256"] for s in bom["shards"]] == [s["sha256"] for s in plain["shards"]]
    assert [s["sha256"] for s in bom["shards"]] == [s["sha256"] for s in plain["shards"]]


def test_bridge_camera_that_no_trajectory_has_fails_naming_the_cameras(sample_root, tmp_path):
    data = json.loads(json.dumps({"name": "b", "sources": [{"kind": "bridge_v2", "camera": "images2",
                                                            "media": str(sample_root / "bridge" / "raw")}]}))
    with pytest.raises(SourceError, match="no trajectory has camera 'images2'.*images0"):
        build_dataset(load_recipe(write_recipe(tmp_path / "b.yaml", data)), tmp_path / "m", workers=0,
                      progress=False)


def test_bridge_trajectories_without_the_camera_are_counted(sample_copy, tmp_path):
    traj = sample_copy / "bridge" / "raw" / Path(*TRAJS) / "traj77"
    write_bridge_traj(traj, 6, "wipe the table")
    (traj / "images0").rename(traj / "images1")  # a trajectory recorded with another camera only
    summary = build_dataset(load_recipe(_bridge_recipe(sample_copy, tmp_path)), tmp_path / "m", workers=0,
                            progress=False)
    assert summary["per_source"]["bridge_v2"]["skipped"].get("missing_camera") == 1
    (row,) = [e for e in Manifest(tmp_path / "m").errors().to_pylist() if e["reason"] == "missing_camera"]
    assert row["clip_id"].endswith("traj77") and "images1" in row["detail"]


def test_a_build_whose_every_clip_fails_exits_nonzero(sample_copy, tmp_path):
    for img in (sample_copy / "bridge" / "raw").rglob("im_*.jpg"):
        img.write_bytes(b"not a jpeg")
    recipe = _bridge_recipe(sample_copy, tmp_path)
    with pytest.raises(BuildError, match=r"all \d+ clips failed or were skipped"):
        build_dataset(load_recipe(recipe), tmp_path / "m", workers=0, progress=False)
    assert Manifest(tmp_path / "m").errors().num_rows > 0  # the reasons are kept for inspect
    assert cli(["build-dataset", str(recipe), "--out", str(tmp_path / "m2"), "--quiet"]) == 2


# --- 8. clean errors ------------------------------------------------------------------------------

def test_inspect_of_a_shard_with_another_schema_is_a_clean_error(sample_root, tmp_path, capsys):
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = tmp_path / "m"
    build_dataset(load_recipe(_bridge_recipe(sample_root, tmp_path)), out, workers=0, progress=False)
    last = max((out / "shards").glob("*.parquet"))
    table = pq.read_table(last)
    # rewritten by another tool (polars writes large_string): concatenating the shards fails in pyarrow
    pq.write_table(table.set_column(table.schema.get_field_index("caption"), "caption",
                                    table.column("caption").cast(pa.large_string())), last)
    assert cli(["inspect", str(out)]) == 2
    err = capsys.readouterr().err
    assert last.name in err and "schema differs" in err and "caption: large_string" in err


# --- 6/7. MCAP recordings ---------------------------------------------------------------------------

def _mcap_build(tmp: Path, sources: list[dict]):
    tmp.mkdir(parents=True, exist_ok=True)
    recipe = write_recipe(tmp / "mcap.yaml", {"name": "logs", "seed": 0, "frames_per_clip": 4, "sources": sources})
    summary = build_dataset(load_recipe(recipe), tmp / "m", workers=0, progress=False)
    return summary, Manifest(tmp / "m").errors().to_pylist()


def test_an_mcap_shorter_than_half_a_window_gets_an_errors_row(tmp_path):
    pytest.importorskip("mcap", reason="MCAP recordings need the mcap extra")
    # its recording writer, imported (not importorskip-ed): a moved file fails here instead of skipping
    from tests.sources import test_mcap_source as mcap_tests
    mcap_tests.write_ros2(tmp_path / "short.mcap", 3)  # 0.2 s of a 10 Hz camera
    mcap_tests.write_ros2(tmp_path / "long.mcap", 40)
    common = {"kind": "mcap", "image_topic": mcap_tests.TOPIC, "clips": "windows", "window_s": 2.0, "text": "wipe"}
    summary, errors = _mcap_build(tmp_path, [{**common, "media": str(tmp_path / "short.mcap")},
                                             {**common, "media": str(tmp_path / "long.mcap")}])
    (row,) = [e for e in errors if e["clip_id"] == "short.mcap"]
    assert (row["status"], row["reason"]) == ("skipped", "too_short") and "window_s 2" in row["detail"]
    assert summary["per_source"]["mcap"]["skipped"] == {"too_short": 1} and summary["total_rows"] > 0


def test_ros2_compressed_image_with_an_empty_schema_definition_is_decoded(tmp_path):
    pytest.importorskip("mcap", reason="MCAP recordings need the mcap extra")
    from mcap.reader import make_reader
    from mcap.writer import Writer

    # its recording writer, imported (not importorskip-ed): a moved file fails here instead of skipping
    from tests.sources import test_mcap_source as mcap_tests

    (tmp_path / "full").mkdir()
    (tmp_path / "bare").mkdir()
    mcap_tests.write_ros2(tmp_path / "full" / "rec.mcap", 30)
    # the same recording as some recorders write it: schema records with an empty definition
    with open(tmp_path / "full" / "rec.mcap", "rb") as src, open(tmp_path / "bare" / "rec.mcap", "wb") as dst:
        w = Writer(dst)
        w.start()
        schemas, channels = {}, {}
        for schema, channel, msg in make_reader(src).iter_messages():
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, b"")
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding, schemas[schema.id])
            w.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()
    source = {"kind": "mcap", "image_topic": mcap_tests.TOPIC, "text": "wipe"}
    full, _ = _mcap_build(tmp_path / "a", [{**source, "media": str(tmp_path / "full" / "rec.mcap")}])
    bare, errors = _mcap_build(tmp_path / "b", [{**source, "media": str(tmp_path / "bare" / "rec.mcap")}])
    assert errors == [] and bare["total_rows"] == full["total_rows"] == 4
    assert [r["image_sha256"] for r in Manifest(tmp_path / "b" / "m").rows(["image_sha256"])] == \
        [r["image_sha256"] for r in Manifest(tmp_path / "a" / "m").rows(["image_sha256"])]


def test_an_unknown_ros2_type_with_an_empty_definition_names_the_cause():
    from mcap.records import Channel, Schema

    from scr_ft.errors import ClipError
    from scr_ft.sources.mcap.schemas import Decoders

    schema = Schema(id=1, name="acme_msgs/msg/Frame", encoding="ros2msg", data=b"")
    channel = Channel(id=1, topic="/cam", message_encoding="cdr", schema_id=1, metadata={})
    with pytest.raises(ClipError, match="acme_msgs/msg/Frame' has an empty definition"):
        Decoders().decode(schema, channel, b"\x00\x01\x00\x00")


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads /proc to find the processes")
def test_torchrun_and_its_ranks_die_with_scr_ft_train(tmp_path):
    """The chain `scr-ft train --gpus N` starts: our process -> torchrun (through the wrapper) -> rank."""
    from scr_ft.train.launch import _TORCHRUN, PARENT_PID_ENV

    rank = tmp_path / "rank.py"
    rank.write_text("import os, time\nfrom scr_ft.lock import die_with_parent\n"
                    f"die_with_parent(int(os.environ[{PARENT_PID_ENV!r}]))\n"
                    f"open({str(tmp_path / 'pid')!r} + os.environ['RANK'], 'w').write(str(os.getpid()))\n"
                    "time.sleep(300)\n")
    parent = (f"import os, subprocess, sys, time; subprocess.run([sys.executable, '-c', {_TORCHRUN!r}, '--standalone', "
              f"'--nproc_per_node=1', {str(rank)!r}], env={{**os.environ, {PARENT_PID_ENV!r}: str(os.getpid())}}); "
              "time.sleep(300)")
    proc = subprocess.Popen([sys.executable, "-c", parent], cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert _wait_for(lambda: (tmp_path / "pid0").is_file() and (tmp_path / "pid0").read_text(), timeout=120)
        torchrun = _children(proc.pid)
        rank_pid = int((tmp_path / "pid0").read_text())
    finally:
        proc.kill()  # kill -9 of `scr-ft train` only
        proc.wait()
    assert torchrun and _wait_for(lambda: not any(_alive(p) for p in [*torchrun, rank_pid]), timeout=30)


# --- 9. every path a source reads stays in its root; captions and clip ids are checked --------------

def _build_one(tmp: Path, source: dict, name: str = "m"):
    recipe = load_recipe(write_recipe(tmp / f"{name}.yaml", {"name": name, "seed": 0, "sources": [source]}))
    summary = build_dataset(recipe, tmp / name, workers=0, progress=False)
    m = Manifest(tmp / name)
    return summary, list(m.rows(["sample_id", "clip_id", "media_path", "caption", "image_sha256"])), \
        m.errors().to_pylist()


def _reasons(errors: list[dict]) -> dict[str, str]:
    return {e["clip_id"]: e["reason"] for e in errors}


def test_ssv2_ids_that_leave_the_media_root_are_refused(sample_copy, tmp_path):
    media = sample_copy / "20bn-something-something-v2"
    outside = sample_copy / "outside"
    outside.mkdir()
    shutil.copy(media / "1001.webm", outside / "x.webm")  # readable: only the check keeps it out
    labels = json.loads((sample_copy / "labels" / "train.json").read_text())
    labels += [{"id": str(outside / "x"), "label": "absolute id", "template": "", "placeholders": []},
               {"id": "../outside/x", "label": "relative id", "template": "", "placeholders": []}]
    (sample_copy / "labels" / "train.json").write_text(json.dumps(labels))
    summary, rows, errors = _build_one(tmp_path, {"kind": "ssv2", "media": str(media),
                                                  "annotations": str(sample_copy / "labels" / "train.json")})
    assert _reasons(errors) == {str(outside / "x"): "path_escape", "../outside/x": "path_escape"}
    assert all(e["status"] == "failed" and "outside the source root" in e["detail"] for e in errors)
    assert {r["media_path"] for r in rows} == {f"{i}.webm" for i in (1001, 1002, 1003, 1004)}
    assert summary["per_source"]["ssv2"]["failed"] == {"path_escape": 2}
    assert summary["per_source"]["ssv2"]["clips"] == 6


def test_epic_paths_outside_the_root_are_refused_and_links_inside_it_followed(sample_copy, tmp_path):
    media = sample_copy / "EPIC-KITCHENS"
    _, ref_rows, _ = _build_one(tmp_path, {"kind": "epic_kitchens_100", "media": str(media),
                                             "annotations": str(sample_copy / "EPIC_100_train.csv")}, "ref")
    # inside the root: the MP4 and the frame folder's JPEGs are links to files elsewhere under it
    (media / "store").mkdir()
    (media / "P01" / "videos" / "P01_01.MP4").rename(media / "store" / "P01_01.MP4")
    (media / "P01" / "videos" / "P01_01.MP4").symlink_to("../../store/P01_01.MP4")
    for jpg in sorted((media / "P03" / "rgb_frames" / "P03_03").glob("*.jpg")):
        jpg.rename(media / "store" / jpg.name)
        jpg.symlink_to(media / "store" / jpg.name)
    # outside it: a participant_id with `..`, and a frame folder whose JPEGs link out of the root
    outside = sample_copy / "outside"
    shutil.copytree(media / "store", outside / "P01" / "videos", ignore=shutil.ignore_patterns("*.jpg"))
    shutil.copytree(media / "P03" / "rgb_frames" / "P03_03", media / "P04" / "rgb_frames" / "P04_04",
                    symlinks=True)
    for jpg in (media / "P04" / "rgb_frames" / "P04_04").glob("*.jpg"):
        shutil.copy(media / "store" / jpg.name, outside / jpg.name)
        jpg.unlink()
        jpg.symlink_to(outside / jpg.name)
    rows = [epic_row(*r) for r in EPIC_SAMPLE]
    escaped = epic_row("P01_01_7", 1, 180, "open fridge")
    escaped["participant_id"] = "../outside/P01"
    linked = epic_row("P04_04_0", 5, 60, "turn on tap")
    rows += [escaped, linked]
    write_epic_csv(sample_copy / "EPIC_100_train.csv", rows)
    summary, got_rows, errors = _build_one(tmp_path, {"kind": "epic_kitchens_100", "media": str(media),
                                                      "annotations": str(sample_copy / "EPIC_100_train.csv")})
    assert _reasons(errors) == {"P01_01_7": "path_escape", "P04_04_0": "path_escape"}
    assert "EPIC_100_train.csv:10" in {e["clip_id"]: e["detail"] for e in errors}["P01_01_7"]
    assert not any(r["media_path"].startswith("..") for r in got_rows)
    # the links inside the root read the same frames as the files did
    assert {r["sample_id"]: r["image_sha256"] for r in got_rows} == \
        {r["sample_id"]: r["image_sha256"] for r in ref_rows}
    assert summary["per_source"]["epic_kitchens_100"]["failed"] == {"path_escape": 2}


def test_bridge_links_out_of_the_root_are_refused_and_links_inside_it_followed(sample_copy, tmp_path):
    raw = sample_copy / "bridge" / "raw"
    group = raw / Path(*TRAJS[:-1]) / "traj_group0"
    _, ref_rows, _ = _build_one(tmp_path, {"kind": "bridge_v2", "media": str(raw)}, "ref")
    outside = sample_copy / "outside"
    outside.mkdir()
    # inside: traj0's camera folder is a link to a folder elsewhere under the root
    (group / "traj0" / "images0").rename(raw / "kept_images")
    (group / "traj0" / "images0").symlink_to(raw / "kept_images")
    # outside: a camera folder, one trajectory's JPEGs, and a lang.txt that lead out of the root
    write_bridge_traj(group / "traj5", 12, "stack the cups")
    (group / "traj5" / "images0").rename(outside / "images0")
    (group / "traj5" / "images0").symlink_to(outside / "images0")
    write_bridge_traj(group / "traj6", 12, "stack the cups")
    for jpg in (group / "traj6" / "images0").glob("*.jpg"):
        jpg.rename(outside / f"t6_{jpg.name}")
        jpg.symlink_to(outside / f"t6_{jpg.name}")
    write_bridge_traj(group / "traj7", 12, None)
    (outside / "secret.txt").write_text("a line from outside the dataset\n")
    (group / "traj7" / "lang.txt").symlink_to(outside / "secret.txt")
    # trajectory folders: one linked out of the root (refused), one linked to a folder in it (read)
    write_bridge_traj(outside / "traj8", 12, "wipe the stove")
    (group / "traj8").symlink_to(outside / "traj8")
    (group / "traj1").rename(raw / "stored_traj1")
    (group / "traj1").symlink_to(raw / "stored_traj1")
    (group / "loop").symlink_to(group)  # a link back up: walked once, not forever
    (group / "self").symlink_to("self")  # a link to itself: not a folder at all
    summary, rows, errors = _build_one(tmp_path, {"kind": "bridge_v2", "media": str(raw)})
    reasons = {k.rsplit("/", 1)[-1]: v for k, v in _reasons(errors).items()}
    assert reasons == {"traj3": "no_language", "traj5": "path_escape", "traj6": "path_escape",
                       "traj7": "path_escape", "traj8": "path_escape"}
    assert "a line from outside" not in json.dumps(errors) + json.dumps([r["caption"] for r in rows])
    assert {r["sample_id"]: r["image_sha256"] for r in rows} == {r["sample_id"]: r["image_sha256"] for r in ref_rows}
    assert summary["per_source"]["bridge_v2"]["failed"] == {"path_escape": 4}


def test_captions_with_control_characters_or_undecodable_bytes_are_refused(sample_copy, tmp_path):
    rows = [epic_row(*r) for r in EPIC_SAMPLE]
    rows[1]["narration"] = "take\x00 milk"
    rows[2]["narration"] = "pour \x1b[2Jmilk"
    write_epic_csv(sample_copy / "EPIC_100_train.csv", rows)
    summary, got, errors = _build_one(tmp_path, {"kind": "epic_kitchens_100",
                                                 "media": str(sample_copy / "EPIC-KITCHENS"),
                                                 "annotations": str(sample_copy / "EPIC_100_train.csv")}, "epic")
    assert _reasons(errors) == {"P01_01_1": "bad_caption", "P01_01_2": "bad_caption"}
    detail = {e["clip_id"]: e["detail"] for e in errors}
    assert detail["P01_01_1"].startswith("EPIC_100_train.csv:3: text has control character U+0000")
    assert "U+001B" in detail["P01_01_2"]
    assert len({r["clip_id"] for r in got}) == 6 and all(r["caption"].isprintable() for r in got)

    lang = sample_copy / "bridge" / "raw" / Path(*TRAJS) / "traj1" / "lang.txt"
    lang.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xd8\xff\xe0")  # a binary file named lang.txt
    summary, got, errors = _build_one(tmp_path, {"kind": "bridge_v2", "media": str(sample_copy / "bridge" / "raw")},
                                      "bridge")
    reasons = {k.rsplit("/", 1)[-1]: v for k, v in _reasons(errors).items()}
    assert reasons == {"traj1": "bad_caption", "traj3": "no_language"}
    assert "undecodable bytes" in next(e for e in errors if e["reason"] == "bad_caption")["detail"]
    assert summary["per_source"]["bridge_v2"]["failed"] == {"bad_caption": 1}


def test_a_clip_id_listed_twice_is_counted_once_and_the_repeat_refused(sample_copy, tmp_path, capsys):
    from scr_ft.pipeline.build import format_summary

    rows = [epic_row(*r) for r in EPIC_SAMPLE[:1]]
    rows.append(epic_row("P01_01_0", 200, 420, "take milk"))  # the same narration_id, another clip
    write_epic_csv(sample_copy / "EPIC_100_train.csv", rows)
    summary, got, errors = _build_one(tmp_path, {"kind": "epic_kitchens_100",
                                                 "media": str(sample_copy / "EPIC-KITCHENS"),
                                                 "annotations": str(sample_copy / "EPIC_100_train.csv")}, "epic")
    (err,) = errors
    assert (err["clip_id"], err["status"], err["reason"]) == ("P01_01_0", "failed", "duplicate_clip_id")
    assert err["detail"] == "EPIC_100_train.csv:3: clip id 'P01_01_0' is listed again (first at EPIC_100_train.csv:2)"
    assert len(got) == 4 and len({r["sample_id"] for r in got}) == 4
    assert {r["caption"] for r in got} == {"Human hand open fridge"}  # the first row keeps the id
    c = summary["per_source"]["epic_kitchens_100"]
    assert (c["clips"], c["clips_ok"], c["failed"]) == (2, 1, {"duplicate_clip_id": 1})
    assert "4 rows from 1/2 clips" in format_summary(summary)

    # the same id in two label files of one SS-v2 source
    labels = sample_copy / "labels"
    (labels / "validation.json").write_text(json.dumps([{"id": "1002", "label": "closing drawer",
                                                         "template": "", "placeholders": []}]))
    summary, got, errors = _build_one(tmp_path, {
        "kind": "ssv2", "media": str(sample_copy / "20bn-something-something-v2"),
        "annotations": [str(labels / "train.json"), str(labels / "validation.json")]}, "ssv2")
    assert _reasons(errors) == {"1002": "duplicate_clip_id"}
    assert "closing drawer" not in {r["caption"] for r in got}
    assert summary["per_source"]["ssv2"]["clips"] == 5 and summary["per_source"]["ssv2"]["clips_ok"] == 4


def test_ssv2_labels_with_lone_surrogates_or_a_nul_in_the_id_get_errors_rows(sample_copy, tmp_path):
    labels = json.loads((sample_copy / "labels" / "train.json").read_text())
    labels[0]["label"] = "pushing cup \ud800 right"  # valid JSON (an escape), not encodable text
    labels.append({"id": "10\u000005", "label": "opening drawer", "template": "", "placeholders": []})
    labels.append({"id": "\ud801", "label": "opening drawer", "template": "", "placeholders": []})
    (sample_copy / "labels" / "train.json").write_text(json.dumps(labels))  # ensure_ascii: escapes kept
    summary, rows, errors = _build_one(tmp_path, {"kind": "ssv2", "media": str(sample_copy / "20bn-something-something-v2"),
                                                  "annotations": str(sample_copy / "labels" / "train.json")})
    assert _reasons(errors) == {"1001": "bad_caption", "10\x0005": "malformed_row", "\\ud801": "malformed_row"}
    assert "lone surrogate U+D800" in {e["clip_id"]: e["detail"] for e in errors}["1001"]
    assert len(rows) == 12 and summary["per_source"]["ssv2"]["failed"] == {"bad_caption": 1, "malformed_row": 2}


def test_annotation_files_that_are_not_utf8_fail_naming_the_file(sample_copy, tmp_path, capsys):
    csv_path = sample_copy / "EPIC_100_train.csv"
    csv_path.write_bytes(csv_path.read_bytes().replace(b"take milk", b"take m\xefk"))  # Latin-1, not UTF-8
    assert cli(["build-dataset", str(_epic_recipe(sample_copy, tmp_path)), "--out", str(tmp_path / "e"),
                "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "EPIC_100_train.csv: line 3 (byte " in err and "not UTF-8" in err
    labels = sample_copy / "labels" / "train.json"
    labels.write_bytes(labels.read_bytes().replace(b"opening drawer", b"opening \xff drawer"))
    data = demo_recipe_dict(sample_copy)
    data["sources"] = data["sources"][1:2]
    assert cli(["build-dataset", str(write_recipe(tmp_path / "s.yaml", data)), "--out", str(tmp_path / "s"),
                "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "train.json: byte " in err and "not UTF-8" in err
    assert not (tmp_path / "e").exists() and not (tmp_path / "s").exists()  # nothing was started
