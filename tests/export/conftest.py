"""Fixtures for export tests: a tiny pipeline, a tiny manifest and a 2-step CPU run (with EMA)."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def base_model(tmp_path_factory) -> Path:
    from scr_ft.models import build_tiny_pipeline

    out = tmp_path_factory.mktemp("tiny_base") / "pipe"
    build_tiny_pipeline(out, seed=0)
    return out


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory, base_model) -> Path:
    """2 optimizer steps on 16 synthetic rows, a checkpoint after each, EMA on."""
    from accelerate.state import AcceleratorState, GradientState, PartialState

    from scr_ft.train.config import TrainConfig
    from scr_ft.train.launch import run_train
    from scr_ft.train.synthetic import write_synthetic_manifest

    root = tmp_path_factory.mktemp("run")
    manifest = write_synthetic_manifest(root / "manifest", [8, 8])
    cfg = TrainConfig(data=str(manifest), pretrained=str(base_model), output_dir=str(root / "run"), cpu=True,
                      gpus=1, batch_size=4, resolution=64, num_workers=0, checkpoint_every=1, log_every=1,
                      report_to="none", max_steps=2, ema=True, ema_decay=0.5, learning_rate=1e-3)
    try:
        assert run_train(cfg) == 0
    finally:  # accelerate keeps process-global state
        AcceleratorState._reset_state(reset_partial_state=True)
        GradientState._reset_state()
        PartialState._reset_state()
    return root / "run"


@pytest.fixture(scope="session")
def exported(tmp_path_factory, trained_run) -> Path:
    from scr_ft.export import export_checkpoint

    out = tmp_path_factory.mktemp("exports") / "scr-ft-v1"
    export_checkpoint(trained_run, out)
    return out
