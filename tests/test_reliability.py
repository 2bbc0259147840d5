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
from scr_ft.lock import HOST, FolderLock, LockHeld, die_with_parent, remove_leftovers
from scr_ft.manifest import Manifest
from scr_ft.pipeline import BuildError, build_dataset
from scr_ft.sample_data import EPIC_SAMPLE, epic_row, write_bridge_traj, write_epic_csv
from scr_ft.sources import SourceError
from tests.conftest import cli, demo_recipe_dict, write_recipe

REPO = Path(__file__).resolve().parents[1]
TRAJS = ("toykitchen1", "2023-05-01_10-00-00", "raw", "traj_group0")


def _bridge_recipe(root: Path, tmp: Path, name: str = "r.yaml", **top) -> Path:
    data = {"name": "bridge", "seed": 0, "clips_per_shard": 2, **top,
            "sources": [{"kind": "bridge_v2", "media": str(root / "bridge" / "raw")}]}
    return write_recipe(tmp / name, data)


BRIDGE_ROWS = 12  # the sample's Bridge trajectories, as the demo manifest holds them (tests/test_sources.py)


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
        assert build_dataset(recipe, out, workers=0, progress=False, shard_index=i, num_jobs=2) is None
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
    mcap_tests = pytest.importorskip("tests.test_mcap_source")
    mcap_tests.write_ros2(tmp_path / "short.mcap", 3)  # 0.2 s of a 10 Hz camera
    mcap_tests.write_ros2(tmp_path / "long.mcap", 40)
    common = {"kind": "mcap", "image_topic": mcap_tests.TOPIC, "clips": "windows", "window_s": 2.0, "text": "wipe"}
    summary, errors = _mcap_build(tmp_path, [{**common, "media": str(tmp_path / "short.mcap")},
                                             {**common, "media": str(tmp_path / "long.mcap")}])
    (row,) = [e for e in errors if e["clip_id"] == "short.mcap"]
    assert (row["status"], row["reason"]) == ("skipped", "too_short") and "window_s 2" in row["detail"]
    assert summary["per_source"]["mcap"]["skipped"] == {"too_short": 1} and summary["total_rows"] > 0


def test_ros2_compressed_image_with_an_empty_schema_definition_is_decoded(tmp_path):
    mcap_tests = pytest.importorskip("tests.test_mcap_source")
    from mcap.reader import make_reader
    from mcap.writer import Writer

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
