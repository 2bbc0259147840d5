"""Shared fixtures: sample data in the real layouts (generated once per session) and recipes."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest
import yaml

from scr_ft.sample_data import make_sample_data


def pytest_configure(config):
    """Under pytest-xdist (`make test`: two workers), each worker gets its share of the cores, for its
    own torch ops and for the processes its tests start (OMP_NUM_THREADS): two workers on two cores
    that each ran two threads would queue behind each other. A variable the caller set is kept."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0"))
    if workers > 1:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        threads = str(max(1, cores // workers))
        os.environ.setdefault("OMP_NUM_THREADS", threads)
        os.environ.setdefault("MKL_NUM_THREADS", threads)
        if "torch" in sys.modules:  # already imported (a plugin): its pool is sized; resize it
            sys.modules["torch"].set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
    if getattr(config.option, "loadscopereorder", None):
        # --dist loadfile hands files out in the collection order that LONG_FILES sets (below),
        # not pytest-xdist's own, most tests first
        config.option.loadscopereorder = False


# The longest test files, longest first, with their seconds in `make test` (2 workers on a loaded
# 2-core machine, --durations): under `--dist loadfile` a worker takes the next file when it is free,
# so the long ones start first and the many short files fill in behind them, and the two workers
# finish together instead of one running a 4-minute file alone at the end. (pytest-xdist's own order,
# files with the most tests first, put these last: most have one or two tests.) Files not listed
# follow in collection order. Only the order changes, never which tests run.
LONG_FILES = {
    "tests/probe/test_probe_quick.py": 280,
    "tests/probe/test_reproduce_mini.py": 240,
    "tests/train/test_ddp_resume.py": 140,
    "tests/probe/test_probe_units.py": 100,
    "tests/policy/test_lerobot_policy.py": 95,
    "tests/probe/test_export_hook.py": 60,
    "tests/export/test_export_kills.py": 50,
    "tests/probe/test_metaworld.py": 45,
    "tests/train/test_reliability_train.py": 35,
    "tests/train/test_models.py": 30,
    "tests/project/test_gpu_check.py": 27,
    "tests/export/test_export_interop.py": 25,
    "tests/pipeline/test_dedup.py": 25,
    "tests/executors/test_executors.py": 25,
    "tests/probe/test_envpool.py": 21,
}


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist, the files of LONG_FILES first (longest first), each file's tests in their
    order; the workers' collection order is the order the controller hands files out in."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    rank = {path: k for k, path in enumerate(sorted(LONG_FILES, key=lambda f: -LONG_FILES[f]))}
    root = Path(str(config.rootpath))

    def key(item):
        path = Path(str(item.path)).relative_to(root).as_posix() if Path(str(item.path)).is_relative_to(root) else ""
        return rank.get(path, len(rank))

    items.sort(key=key)  # stable: each file's tests, and the unlisted files, keep their order


def one_torch_thread():
    """A fixture body for folders whose tests run the tiny model (tests/probe, tests/policy opt in with
    `pytest.fixture(autouse=True)(one_torch_thread)`): its small ops run ~15x faster on one thread
    when the cores are shared."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def built_once(tmp_path_factory, name: str, build) -> Path:
    """The folder `build(folder)` writes, made once per test run and then read by every test that asks.

    Under pytest-xdist each worker has its own session, so a session fixture would be built once per
    worker; here the first worker to ask builds it in the folder the workers' temporary folders share,
    under a file lock, and the others wait for it and read the same files. Tests treat it as read-only
    (a test that changes data copies it first: `sample_copy`)."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        folder = tmp_path_factory.mktemp(name)
        build(folder)
        return folder
    import fcntl

    shared = tmp_path_factory.getbasetemp().parent  # pytest-of-<user>/pytest-N: one per run, all workers
    folder, done = shared / f"shared-{name}", shared / f"shared-{name}.done"
    with open(shared / f"shared-{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, also if this worker dies
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)  # a worker that failed half-way left it
            folder.mkdir()
            build(folder)
            done.touch()
    return folder


@pytest.fixture(scope="session")
def sample_root(tmp_path_factory) -> Path:
    return built_once(tmp_path_factory, "sample_data", make_sample_data)


@pytest.fixture
def sample_copy(sample_root, tmp_path) -> Path:
    """A private copy of the sample data that a test may damage."""
    dst = tmp_path / "data"
    shutil.copytree(sample_root, dst)
    return dst


def load_script(relative: str):
    """A repository script (bench/, scripts/) as a module, for tests of its functions."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / relative
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = mod  # dataclasses defined in it look their module up there
    spec.loader.exec_module(mod)
    return mod


def cli(argv: list) -> int:
    """`scr-ft ARGV` run in this process through the console script's entry point; returns the exit code.

    argparse's own exits (bad flags: 2, --help: 0) come back as return codes too, so a test asserts the
    code a user's shell would see.
    """
    from scr_ft.cli import main

    try:
        return main([str(a) for a in argv])
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 1)


def reset_accelerate_state() -> None:
    """Forget accelerate's process-global state (accelerator, process and gradient state).

    accelerate has no public reset function (its `_reset_state` methods are private); its own test suite
    resets through the public `AccelerateTestCase.tearDown`, so we call that: whatever else a later
    accelerate needs reset arrives with it.
    """
    if "accelerate.state" not in sys.modules:
        return  # never imported: there is no state
    from accelerate.test_utils.testing import AccelerateTestCase

    AccelerateTestCase().tearDown()


@pytest.fixture(autouse=True)
def fresh_accelerate_state():
    """Each test that trains in-process leaves accelerate as it found it."""
    yield
    reset_accelerate_state()


def demo_recipe_dict(root: Path, **top) -> dict:
    return {
        "name": "test",
        "seed": 0,
        "clips_per_shard": 3,
        **top,
        "sources": [
            {"kind": "epic_kitchens_100", "annotations": str(root / "EPIC_100_train.csv"),
             "media": str(root / "EPIC-KITCHENS")},
            {"kind": "ssv2", "annotations": str(root / "labels" / "train.json"),
             "media": str(root / "20bn-something-something-v2")},
            {"kind": "bridge_v2", "media": str(root / "bridge" / "raw")},
        ],
    }


def write_recipe(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory) -> Path:
    """The tiny random SD-like pipeline folder (SD-1.5's block structure), built once."""
    from scr_ft.models import build_tiny_pipeline

    return built_once(tmp_path_factory, "tiny", lambda root: build_tiny_pipeline(root / "pipe", seed=0)) / "pipe"


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory, tiny_model) -> Path:
    """2 optimizer steps of the tiny model on 16 synthetic rows, a checkpoint after each, EMA on."""
    from scr_ft.train.config import TrainConfig
    from scr_ft.train.launch import run_train
    from tests.synthetic import write_synthetic_manifest

    def build(root: Path) -> None:
        manifest = write_synthetic_manifest(root / "manifest", [8, 8])
        cfg = TrainConfig(data=str(manifest), pretrained=str(tiny_model), output_dir=str(root / "run"), cpu=True,
                          gpus=1, batch_size=4, resolution=64, num_workers=0, checkpoint_every=1, log_every=1,
                          report_to="none", max_steps=2, ema=True, ema_decay=0.5, learning_rate=1e-3)
        try:
            assert run_train(cfg) == 0
        finally:  # a session fixture: the test that asked for it must not inherit its state
            reset_accelerate_state()

    return built_once(tmp_path_factory, "run", build) / "run"


@pytest.fixture(scope="session")
def exported(tmp_path_factory, trained_run) -> Path:
    """An export of the shared 2-step tiny run (trained at 64 px, no preset named)."""
    from scr_ft.export import export_checkpoint

    return built_once(tmp_path_factory, "exports", lambda root: export_checkpoint(trained_run, root / "scr-ft-v1")) \
        / "scr-ft-v1"
