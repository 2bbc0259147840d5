"""`scr-ft train --probe-every N`: the offline probe proxy is logged at checkpoints."""

import json
import math

import pytest

from scr_ft.errors import ConfigError
from scr_ft.train.config import TrainConfig


def test_probe_every_logs_the_proxy_at_checkpoints(tiny_model, light_demos, tmp_path):
    from accelerate.state import AcceleratorState, GradientState, PartialState

    from scr_ft.train.launch import run_train
    from scr_ft.train.synthetic import write_synthetic_manifest

    manifest = write_synthetic_manifest(tmp_path / "manifest", [8])
    cfg = TrainConfig(data=str(manifest), pretrained=str(tiny_model), output_dir=str(tmp_path / "run"), cpu=True,
                      gpus=1, batch_size=4, resolution=64, num_workers=0, checkpoint_every=1, log_every=1,
                      report_to="none", max_steps=2, probe_every=2, probe_demos=str(light_demos))
    try:
        assert run_train(cfg) == 0
    finally:
        AcceleratorState._reset_state(reset_partial_state=True)
        GradientState._reset_state()
        PartialState._reset_state()
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    probes = [r for r in rows if "probe_action_mse" in r]
    assert [r["step"] for r in probes] == [2]  # only at multiples of probe_every
    assert math.isfinite(probes[0]["probe_action_mse"]) and probes[0]["probe_action_mse"] > 0
    assert "probe_action_mse/light_on" in probes[0]
    assert [r["step"] for r in rows if "loss" in r] == [1, 2]


def test_probe_every_must_follow_checkpoints():
    cfg = TrainConfig(data="m", output_dir="r", checkpoint_every=500, probe_every=750)
    with pytest.raises(ConfigError, match="probe_every: 750 must be a multiple of checkpoint_every"):
        cfg.validate()
