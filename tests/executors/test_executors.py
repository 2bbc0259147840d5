"""Same pipeline, interchangeable executors: local, Ray, SLURM-array slices; any filesystem."""

import json
import multiprocessing as mp
import os
import time

import pytest

from scr_ft.config import load_recipe
from scr_ft.errors import ManifestError
from scr_ft.executors import RayExecutor
from scr_ft.manifest import Manifest
from scr_ft.pipeline import build_dataset, merge_manifests
from tests.conftest import cli, demo_recipe_dict, write_recipe


def _recipe(root, tmp):
    return load_recipe(write_recipe(tmp / "recipe.yaml", demo_recipe_dict(root, clips_per_shard=2)))


def _shards(summary):
    return [(s["file"], s["rows"], s["sha256"]) for s in summary["shards"]]


@pytest.fixture(scope="module")
def reference(sample_root, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ref")
    return _shards(build_dataset(_recipe(sample_root, tmp), tmp / "m", workers=2, progress=False))


@pytest.mark.slow
def test_ray_executor_gives_the_local_shards(sample_root, tmp_path, reference):
    pytest.importorskip("ray", reason="the Ray executor needs the ray extra: pip install 'scr-ft[ray]'")
    summary = build_dataset(_recipe(sample_root, tmp_path), tmp_path / "m", RayExecutor(workers=2), progress=False)
    assert _shards(summary) == reference


def test_slurm_array_slices_then_merge_give_the_local_shards(sample_root, tmp_path, reference, monkeypatch, capsys):
    recipe = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root, clips_per_shard=2))
    out = tmp_path / "m"
    for task_id in (11, 10):  # array tasks 10-12, run out of order
        monkeypatch.setenv("SLURM_ARRAY_TASK_ID", str(task_id))
        monkeypatch.setenv("SLURM_ARRAY_TASK_MIN", "10")
        monkeypatch.setenv("SLURM_ARRAY_TASK_COUNT", "3")
        assert cli(["build-dataset", str(recipe), "--out", str(out), "--executor", "slurm", "--quiet"]) == 0
    assert not (out / "manifest.json").exists()
    built = sorted(p.name for p in (out / "stats").iterdir())
    assert built == [f"shard-{i:05d}.json" for i in range(8) if i % 3 in (0, 1)]
    with pytest.raises(ManifestError, match=r"2 of 8 shards not complete: \[2, 5\]"):
        merge_manifests(out)
    assert cli(["build-dataset", str(recipe), "--out", str(out), "--shard-index", "2", "--num-shards", "3",
                 "--quiet"]) == 0
    assert cli(["merge-manifests", str(out)]) == 0
    assert _shards(Manifest(out).summary) == reference
    # a shard changed after its job finished is caught by the merge
    (out / "manifest.json").unlink()
    shard = out / "shards" / "shard-00004.parquet"
    shard.write_bytes(shard.read_bytes()[:-1] + b"\1")
    with pytest.raises(ManifestError, match="shard-00004.parquet: sha256 differs"):
        merge_manifests(out)


def test_output_on_a_filesystem_uri(sample_root, tmp_path, reference):
    uri = (tmp_path / "m").as_uri()  # file:///...
    summary = build_dataset(_recipe(sample_root, tmp_path), uri, workers=2, progress=False)
    assert _shards(summary) == reference
    assert Manifest(uri).num_rows == Manifest(tmp_path / "m").num_rows == 60
    assert Manifest(uri).verify() == []


def test_output_on_an_fsspec_filesystem(sample_root, tmp_path, reference):
    pytest.importorskip("fsspec")
    uri = "memory://scr-ft-test/m"  # process-local: inline workers only
    summary = build_dataset(_recipe(sample_root, tmp_path), uri, workers=0, progress=False)
    assert _shards(summary) == reference
    manifest = Manifest(uri)
    assert manifest.verify() == [] and manifest.errors().num_rows == 1
    rows = list(manifest.rows(["sample_id", "caption"]))
    assert len(rows) == 60 and rows[0]["caption"].startswith("Human hand ")
    summary_json = json.loads(manifest.folder.read_text("manifest.json"))
    assert summary_json["num_shards"] == 8


def test_bad_slice_flags(sample_root, tmp_path, capsys):
    recipe = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root))
    assert cli(["build-dataset", str(recipe), "--out", str(tmp_path / "m"), "--shard-index", "3",
                 "--num-shards", "3"]) == 2
    assert cli(["build-dataset", str(recipe), "--out", str(tmp_path / "m"), "--executor", "slurm"]) == 2
    assert "SLURM_ARRAY_TASK_ID" in capsys.readouterr().err


def test_each_executor_owns_its_slice_and_slurm_reads_the_array_task(sample_root, tmp_path):
    from scr_ft.executors import ExecutorError, LocalExecutor, SlurmExecutor, make_executor

    env = {"SLURM_ARRAY_TASK_ID": "12", "SLURM_ARRAY_TASK_MIN": "10", "SLURM_ARRAY_TASK_COUNT": "3"}
    ex = SlurmExecutor(workers=0, environ=env)
    assert (ex.job_index, ex.num_jobs, ex.workers) == (2, 3, 0) and [i for i in range(8) if ex.owns(i)] == [2, 5]
    assert "slurm, 0 worker(s), job 2 of 3" == ex.describe()
    assert SlurmExecutor(job_index=0, num_jobs=2, environ=env).num_jobs == 2  # explicit flags win
    assert isinstance(make_executor("slurm", job_index=1, num_jobs=2), SlurmExecutor)
    assert not LocalExecutor().sliced and LocalExecutor().owns(7)
    with pytest.raises(ExecutorError, match="SLURM_ARRAY_TASK_ID, SLURM_ARRAY_TASK_COUNT not set"):
        SlurmExecutor(environ={})
    with pytest.raises(ExecutorError, match="go together"):
        LocalExecutor(job_index=1)
    with pytest.raises(ExecutorError, match=r"--shard-index 3 must be in \[0, --num-shards 3\)"):
        LocalExecutor(job_index=3, num_jobs=3)
    with pytest.raises(ValueError, match="not beside it"):
        build_dataset(_recipe(sample_root, tmp_path), tmp_path / "m", LocalExecutor(0), workers=2)
    assert not (tmp_path / "m").exists()


class _CountingWork:
    """Work that needs no recipe: executors know only the ShardWork protocol (executors/base.py)."""

    clip_timeout_s = 7.0

    def __init__(self):
        self.prepared, self.done = 0, []

    def prepare(self):
        self.prepared += 1

    def __call__(self, task, on_clip=None):
        if task.index == 1:
            raise RuntimeError("bad shard")
        for pos in range(len(task.clips)):
            on_clip(pos)
        self.done.append(task.index)
        return {"shard": task.index}


def test_local_executor_runs_any_shard_work():
    from dataclasses import dataclass, field

    from scr_ft.executors import LocalExecutor, make_executor

    @dataclass
    class Task:
        index: int
        clips: list
        forced: dict = field(default_factory=dict)

    work, clips, shards = _CountingWork(), [], []
    failures = LocalExecutor(workers=0).run(work, [Task(0, ["a", "b"]), Task(1, ["c"]), Task(2, ["d"])],
                                            on_clip_done=clips.append, on_shard_done=shards.append)
    assert work.prepared == 1 and work.done == [0, 2]
    assert [f.index for f in failures] == [1] and "RuntimeError: bad shard" in failures[0].error
    assert shards == [{"shard": 0}, {"shard": 2}] and sum(clips) == 3  # the failed shard counts no clip
    assert LocalExecutor(workers=2).run(work, []) == [] and work.prepared == 1  # nothing to do: no worker starts
    assert make_executor("local").timeout_for(work) == 7.0  # the work's (the recipe's) limit by default
    assert make_executor("ray", clip_timeout_s=2.0).timeout_for(work) == 2.0
    with pytest.raises(ValueError, match="workers must be >= 0"):
        LocalExecutor(workers=-1)


class _MarkingWork:
    """Work whose workers say, by a file each, that they finished starting (and which process they are)."""

    clip_timeout_s = 30.0

    def __init__(self, folder):
        self.folder = folder

    def prepare(self):
        (self.folder / f"ready-{os.getpid()}").write_text("")

    def __call__(self, task, on_clip=None):
        return {"shard": task.index, "pid": os.getpid()}


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_workers_started_while_the_caller_plans_take_the_tasks_then_stop(tmp_path):
    from scr_ft.executors import LocalExecutor
    from scr_ft.pipeline.shard import ShardTask as Task  # tasks cross to the workers pickled

    ex, work, shards = LocalExecutor(workers=2), _MarkingWork(tmp_path), []
    with ex.starting(work):
        deadline = time.monotonic() + 120
        while len(list(tmp_path.glob("ready-*"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)  # "planning": both workers start before any task exists
        ready = {int(p.name.split("-")[1]) for p in tmp_path.glob("ready-*")}
        assert len(ready) == 2
        failures = ex.run(work, [Task(i, ["a"]) for i in range(4)], on_shard_done=shards.append)
    assert failures == [] and sorted(s["shard"] for s in shards) == [0, 1, 2, 3]
    assert {s["pid"] for s in shards} <= ready  # the started workers did the work; no other was spawned
    assert len(list(tmp_path.glob("ready-*"))) == 2 and all(_gone(pid) for pid in ready)
    # a plan that fails (the caller raises inside) leaves no worker behind, started or still starting
    for p in tmp_path.glob("ready-*"):
        p.unlink()
    with pytest.raises(RuntimeError, match="planning failed"), ex.starting(work):
        time.sleep(0.2)
        raise RuntimeError("planning failed")
    assert all(_gone(pid) for pid in {int(p.name.split("-")[1]) for p in tmp_path.glob("ready-*")})
    assert not [p for p in mp.active_children() if p.name.startswith("Process")]


class _AheadWork(_MarkingWork):
    """Work whose coordinator prepares each task (`ahead`, in the parent) before a worker takes it,
    slower than the workers build; shard 2's preparation fails, and that shard goes out as it was."""

    def ahead(self, task):
        import dataclasses

        if task.index == 2:
            raise OSError("the store failed")
        time.sleep(0.2)  # a fetch: the loop waits for it, woken when it is done
        return dataclasses.replace(task, held={"prepared by": (None, str(os.getpid()).encode())})

    def __call__(self, task, on_clip=None):
        return {"shard": task.index, "held": {k: v[1].decode() for k, v in task.held.items()}, "pid": os.getpid()}


def test_the_coordinator_prepares_tasks_ahead_of_the_workers(tmp_path):
    from scr_ft.executors import LocalExecutor
    from scr_ft.pipeline.shard import ShardTask as Task

    ex, work, shards = LocalExecutor(workers=2), _AheadWork(tmp_path), []
    with ex.starting(work):
        deadline = time.monotonic() + 120
        while len(list(tmp_path.glob("ready-*"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)  # both workers idle, waiting, when the tasks come
        failures = ex.run(work, [Task(i, ["a"]) for i in range(6)], on_shard_done=shards.append)
    by_index = {s["shard"]: s for s in shards}
    assert failures == [] and sorted(by_index) == list(range(6))
    assert all(by_index[i]["held"] == {"prepared by": str(os.getpid())} for i in (0, 1, 3, 4, 5))  # none went early
    assert by_index[2]["held"] == {} and all(s["pid"] != os.getpid() for s in shards)


def test_shard_work_crosses_processes_as_plain_data(sample_root, tmp_path):
    import pickle

    from scr_ft.pipeline.shard import ShardWork

    recipe = _recipe(sample_root, tmp_path)
    copy = pickle.loads(pickle.dumps(ShardWork(recipe, str(tmp_path / "m"))))
    assert copy._recipe is None and copy._sources == {}  # re-validated on the other side, sources opened there
    assert copy.recipe_data == recipe.to_dict() and copy.clip_timeout_s == recipe.clip_timeout_s
    copy.prepare()
    assert copy._recipe.to_dict() == recipe.to_dict()
