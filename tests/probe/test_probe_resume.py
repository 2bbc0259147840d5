"""A probe keeps each finished (encoder, task, seed chunk) unit: a resumed probe computes only what is
missing and gives the rows a fresh run gives; changed settings or a torn unit file are computed again."""

from __future__ import annotations

import json

import pytest

from scr_ft.probe import EncoderSpec, ProbeConfig, run_probe
from scr_ft.probe.report import results_markdown
from scr_ft.probe.run import UNITS_DIR, seed_chunks


def _cfg(out, demos, **kw):
    return ProbeConfig.quick(**{"out": str(out), "demos_dir": str(demos), "epochs": 2, "eval_every": 2,
                                "eval_episodes": 2, "horizon": 8, "video_episodes": 0, "seed_chunk": 1, **kw})


def _rows(result):
    return [(r.encoder, r.task, r.seed, r.best_success, r.history) for r in result.rows]


def test_seed_chunks_keep_order_and_cover_every_seed():
    assert seed_chunks((0, 1, 2, 3, 4), 2) == [(0, 1), (2, 3), (4,)]
    assert seed_chunks((5, 7), 0) == [(5, 7)]


@pytest.mark.slow
def test_resumed_probe_keeps_finished_units_and_equals_a_fresh_run(light_demos, tmp_path):
    state = EncoderSpec("state", name="state")
    fresh = run_probe([state], _cfg(tmp_path / "fresh", light_demos, seeds=(0, 1, 2)), progress=False)
    assert not fresh.resumed and len(list((tmp_path / "fresh" / UNITS_DIR).glob("*.json"))) == 3

    out = tmp_path / "grown"
    run_probe([state], _cfg(out, light_demos, seeds=(0,)), progress=False)  # as if killed after seed 0
    grown = run_probe([state], _cfg(out, light_demos, seeds=(0, 1, 2)), progress=False, resume=True)
    assert grown.resumed["units"] == 1 and _rows(grown) == _rows(fresh)
    assert json.loads((out / "results.json").read_text())["resumed"]["units"] == 1

    # a unit torn by a kill is computed again; the others are kept
    units = sorted((out / UNITS_DIR).glob("*.json"))
    units[0].write_text(units[0].read_text()[:20])
    again = run_probe([state], _cfg(out, light_demos, seeds=(0, 1, 2)), progress=False, resume=True)
    assert again.resumed["units"] == 2 and _rows(again) == _rows(fresh)

    # a setting that shapes the rows (the horizon) is another unit: nothing is kept
    other = run_probe([state], _cfg(out, light_demos, seeds=(0, 1, 2), horizon=9), progress=False, resume=True)
    assert not other.resumed
    # without resume every unit is computed again
    assert not run_probe([state], _cfg(out, light_demos, seeds=(0,)), progress=False).resumed


@pytest.mark.slow
def test_an_encoder_may_run_other_seeds_than_the_config(light_demos, tmp_path):
    specs = [EncoderSpec("state", name="state"), EncoderSpec("blind", name="blind")]
    result = run_probe(specs, _cfg(tmp_path, light_demos, seeds=(0, 1)), progress=False, seeds={"blind": (0,)})
    assert sorted({r.seed for r in result.rows if r.encoder == "blind"}) == [0]
    assert sorted({r.seed for r in result.rows if r.encoder == "state"}) == [0, 1]
    table = results_markdown(result)
    assert "seeds |" in table and "| blind |" in table and table.rstrip().endswith("1 |")
    with pytest.raises(ValueError, match="pixels"):
        run_probe(specs, _cfg(tmp_path, light_demos, seeds=(0,)), progress=False, seeds={"pixels": (0,)})


@pytest.mark.slow
def test_probe_command_resumes_with_the_flag(light_demos, tmp_path, capsys):
    import argparse

    from scr_ft.commands.probe import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    words = ["probe", "--encoder", "state", "--quick", "--out", str(tmp_path), "--demos-dir", str(light_demos),
             "--seeds", "2", "--seed-chunk", "1", "epochs=2", "eval_every=2", "eval_episodes=1", "horizon=5",
             "video_episodes=0"]
    args = parser.parse_args(words)
    assert args.func(args) == 0 and "resumed:" not in capsys.readouterr().out
    args = parser.parse_args([*words, "--resume"])
    assert args.func(args) == 0
    assert "resumed: 2 finished unit(s) kept" in capsys.readouterr().out



@pytest.mark.parametrize("kind, model, preset, overrides", [
    ("scr", "tiny", None, {}), ("scr", "export", "metaworld", {"timestep": 10}), ("sd-vae", "export", None, {}),
    ("random", "tiny", None, {"resolution": 64}), ("pixels", "", None, {"grid": 4})])
def test_identity_read_without_weights_equals_the_loaded_encoders(tiny_model, exported, kind, model, preset,
                                                                 overrides):
    """A resumed probe whose units are all kept keys them by `encoder_identity`, which loads nothing:
    it must be the identity the loaded encoder gives (else nothing would be found kept). The tiny model
    has no scr_encoder.json, the export has one."""
    from scr_ft.probe.features import FeatureEncoder, encoder_identity

    path = {"tiny": str(tiny_model), "export": str(exported), "": ""}[model]
    spec = EncoderSpec(kind, path, preset=preset, overrides=dict(overrides))
    assert encoder_identity(spec, "cpu") == FeatureEncoder(spec, device="cpu").identity()
