"""Shared fixtures: sample data in the real layouts (generated once per session) and recipes."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest
import yaml

from scr_ft.sample_data import make_sample_data


@pytest.fixture(scope="session")
def sample_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sample_data")
    make_sample_data(root)
    return root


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

    out = tmp_path_factory.mktemp("tiny") / "pipe"
    build_tiny_pipeline(out, seed=0)
    return out


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory, tiny_model) -> Path:
    """2 optimizer steps of the tiny model on 16 synthetic rows, a checkpoint after each, EMA on."""
    from scr_ft.train.config import TrainConfig
    from scr_ft.train.launch import run_train
    from tests.synthetic import write_synthetic_manifest

    root = tmp_path_factory.mktemp("run")
    manifest = write_synthetic_manifest(root / "manifest", [8, 8])
    cfg = TrainConfig(data=str(manifest), pretrained=str(tiny_model), output_dir=str(root / "run"), cpu=True,
                      gpus=1, batch_size=4, resolution=64, num_workers=0, checkpoint_every=1, log_every=1,
                      report_to="none", max_steps=2, ema=True, ema_decay=0.5, learning_rate=1e-3)
    try:
        assert run_train(cfg) == 0
    finally:  # a session fixture: the test that asked for it must not inherit its state
        reset_accelerate_state()
    return root / "run"


@pytest.fixture(scope="session")
def exported(tmp_path_factory, trained_run) -> Path:
    """An export of the shared 2-step tiny run (trained at 64 px, no preset named)."""
    from scr_ft.export import export_checkpoint

    out = tmp_path_factory.mktemp("exports") / "scr-ft-v1"
    export_checkpoint(trained_run, out)
    return out
