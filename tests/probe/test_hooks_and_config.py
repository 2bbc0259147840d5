"""The export / train hooks, config validation and the markdown table."""

from __future__ import annotations

import json
import math

import pytest

from scr_ft.probe import ProbeConfig, offline_action_error
from scr_ft.probe.envs.demos import DemoSet
from scr_ft.probe.report import ProbeResult, RunRow, results_markdown


def test_offline_action_error_on_tiny_checkpoint(tiny_model, light_demos):
    out = offline_action_error(tiny_model, light_demos, unet=tiny_model / "unet", episodes=2, held_out=1, epochs=3,
                               encoder_overrides={"resolution": 128})
    assert set(out["per_task"]) == {"light_on"} and out["camera"] == "left"
    assert math.isfinite(out["action_mse"]) and out["action_mse"] > 0
    assert out["action_mse"] == out["per_task"]["light_on"]  # one task: its mean is itself
    # every frame of the 2 episodes used is encoded once (the hook keeps no feature cache)
    assert out["frames_encoded"] == sum(len(e.action) for e in DemoSet(light_demos).episodes("light_on", limit=2))
    # the head normalisation reaches the BC fit: the authors' BatchNorm head is another function
    batch = offline_action_error(tiny_model, light_demos, unet=tiny_model / "unet", episodes=2, held_out=1, epochs=3,
                                 encoder_overrides={"resolution": 128}, head_norm="batch")
    assert math.isfinite(batch["action_mse"]) and batch["action_mse"] != out["action_mse"]


def test_config_spec_and_validation():
    assert ProbeConfig.from_spec("franka-kitchen").epochs == 500
    q = ProbeConfig.from_spec("franka-kitchen,quick", out="x")
    assert q.tasks == ("light_on",) and q.out == "x"
    with pytest.raises(ValueError, match="unknown: \\['slow'\\]"):
        ProbeConfig.from_spec("franka-kitchen,slow")
    both = ProbeConfig.from_specs("metaworld,franka-kitchen,quick")
    assert [c.suite for c in both] == ["metaworld", "franka-kitchen"]
    assert both[0].tasks == ("button-press-topdown",) and both[1].tasks == ("light_on",)
    with pytest.raises(ValueError, match="one suite"):
        ProbeConfig.from_spec("metaworld,franka-kitchen")
    mw = ProbeConfig.for_suite("metaworld")
    assert (mw.epochs, mw.batch_size, mw.learning_rate, mw.history, mw.hidden_layers, mw.activation, mw.horizon) == \
        (100, 256, 1e-3, 3, 3, "relu", 500)
    assert mw.seeds == (12345, 23451, 34512) and mw.cameras == ("top_cap2",)
    with pytest.raises(ValueError, match="cameras: 'left' unknown"):
        ProbeConfig.for_suite("metaworld", cameras=("left",)).validate()
    with pytest.raises(ValueError) as e:
        ProbeConfig(tasks=("fly",), epochs=0).validate()
    assert "tasks" in str(e.value) and "epochs" in str(e.value)


def test_markdown_mean_and_standard_error():
    rows = [RunRow("scr", "light_on", "left", s, v, 10) for s, v in enumerate((0.5, 0.7, 0.9))]
    r = ProbeResult(config=ProbeConfig().to_dict(), encoders=[], rows=rows, expert={}, seconds={})
    m, se = r.mean_se("scr")
    assert m == pytest.approx(0.7) and se == pytest.approx(0.2 / math.sqrt(3))
    assert "70.0 ± 11.5" in results_markdown(r)


def test_cli_reports_a_bad_option_without_traceback(tmp_path, capsys):
    from tests.conftest import cli

    assert cli(["probe", "--encoder", "state", "--quick", "--tasks", "fly", "--out", tmp_path]) == 2
    assert "tasks: 'fly' unknown" in capsys.readouterr().err


def test_probe_for_export_returns_the_card_table(tiny_model, light_demos, tmp_path):
    from scr_ft.commands.export import probe_for_export

    result, table = probe_for_export(tiny_model, "franka-kitchen,quick", out=tmp_path / "p", demos_dir=str(light_demos),
                                     epochs=1, eval_every=1, eval_episodes=1, horizon=3, video_episodes=0)
    assert "| this model |" in table and "light_on" in table
    saved = json.loads((tmp_path / "p" / "results.json").read_text())
    assert saved["features_computed"] == result.features_computed
    # a fresh out folder: every frame of the quick protocol's demos (4 light_on episodes, one camera) encoded once
    assert result.features_computed == sum(len(e.action) for e in DemoSet(light_demos).episodes("light_on"))
