"""One config mechanism (config/parse.py) for TrainConfig, EncoderConfig and ProbeConfig, one override
syntax on every command that reads a config, and the commands' exit codes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import yaml

from scr_ft.cli import build_parser
from scr_ft.commands.probe import probe_config_from_args
from scr_ft.commands.train import config_from_args
from scr_ft.config.parse import parse_args
from scr_ft.encoder.config import CONFIG_FILE, EncoderConfig, preset_config, read_encoder_file
from scr_ft.errors import EXIT_BAD_INPUT, ConfigError, RecipeError
from scr_ft.probe.config import ProbeConfig
from scr_ft.train.config import TrainConfig
from tests.conftest import cli, demo_recipe_dict, write_recipe

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


# --- EncoderConfig ------------------------------------------------------------------------------
def test_encoder_config_round_trips_through_dict_and_json_file(tmp_path):
    cfg = EncoderConfig(layers=("mid", "down_2"), timestep=150, prompt="Robot hand", resolution=128,
                        noise="random", attention=True)
    assert EncoderConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.to_dict()["layers"] == ["mid", "down_2"]  # JSON has no tuples
    path = cfg.save(tmp_path / "enc.json")
    assert json.loads(path.read_text())["timestep"] == 150
    back = EncoderConfig.load(path)
    assert back == cfg and back.layers == ("mid", "down_2")


def test_encoder_config_yaml_errors_all_at_once_with_file_and_key(tmp_path):
    path = tmp_path / "enc.yaml"
    path.write_text("timestep: later\nlayers: mid\nspatial: 4\nattention: 1\n")
    with pytest.raises(ConfigError) as e:
        EncoderConfig.load(path)
    text = str(e.value)
    assert text.startswith(f"invalid {path}:")
    for problem in ("timestep: expected an integer, got 'later'", "layers: expected a list",
                    "spatial: unknown key", "attention: expected true/false, got 1"):
        assert problem in text
    assert isinstance(e.value, ValueError)  # callers that caught ValueError still do


def test_scr_encoder_json_of_an_existing_export_still_loads(tmp_path):
    """The fixture is the scr_encoder.json an export wrote (format 1, --preset metaworld)."""
    doc = read_encoder_file(FIXTURES / "scr_encoder_v1")
    assert doc["default_preset"] == "metaworld"
    cfg = EncoderConfig.from_dict(doc["config"])
    assert (cfg.timestep, cfg.compression_dim, cfg.layers) == (200, 3072, ("down_1", "down_2", "down_3", "mid"))
    assert {name: EncoderConfig.from_dict(v) for name, v in doc["presets"].items()}["ovmm"] == preset_config("ovmm")


def test_scr_encoder_json_with_bad_presets_names_file_and_every_key(tmp_path):
    doc = json.loads((FIXTURES / "scr_encoder_v1" / CONFIG_FILE).read_text())
    doc["config"]["timestep"] = "200"
    doc["presets"]["ovmm"]["prompt_text"] = "x"
    (tmp_path / CONFIG_FILE).write_text(json.dumps(doc))
    with pytest.raises(ConfigError) as e:
        read_encoder_file(tmp_path)
    text = str(e.value)
    assert str(tmp_path / CONFIG_FILE) in text
    assert "config.timestep: expected an integer, got '200'" in text
    assert "presets.ovmm.prompt_text: unknown key" in text


def test_encoder_validate_lists_every_problem():
    with pytest.raises(ConfigError) as e:
        EncoderConfig(layers=("mid", "side"), timestep=1000, resolution=100, latent="mode").validate()
    assert [p.split(":")[0] for p in e.value.problems] == ["layers", "timestep", "resolution", "latent"]


# --- ProbeConfig --------------------------------------------------------------------------------
def test_probe_config_round_trips_and_loads_yaml(tmp_path):
    cfg = ProbeConfig.for_suite("metaworld", protocol="quick", seeds=(4, 5), scene_shift=0.02)
    assert ProbeConfig.from_dict(cfg.to_dict()) == cfg
    assert ProbeConfig.load(cfg.save(tmp_path / "p.json")) == cfg
    (tmp_path / "p.yaml").write_text("suite: franka-kitchen\ntasks: [light_on]\nlearning_rate: 3e-4\nseeds: [7]\n")
    loaded = ProbeConfig.load(tmp_path / "p.yaml")
    assert (loaded.tasks, loaded.learning_rate, loaded.seeds) == (("light_on",), 3e-4, (7,))


def test_probe_config_old_lr_key_loads_with_a_warning_and_conflicts_are_errors(tmp_path):
    with pytest.warns(FutureWarning, match="lr is deprecated, write learning_rate"):
        cfg = ProbeConfig.from_dict({"lr": 0.002, "epochs": 3})
    assert cfg.learning_rate == 0.002
    with pytest.warns(FutureWarning, match="ProbeConfig.lr is deprecated"):
        assert cfg.lr == 0.002
    with pytest.raises(ConfigError, match="lr: give learning_rate only"):
        ProbeConfig.from_dict({"lr": 0.002, "learning_rate": 0.001})


def test_probe_config_errors_at_once():
    with pytest.raises(ConfigError) as e:
        ProbeConfig.for_suite("franka-kitchen", epochs="many", seeds=[0, "1"], colour="red")
    text = str(e.value)
    for problem in ("epochs: expected an integer", "seeds[1]: expected an integer", "colour: unknown key"):
        assert problem in text


# --- TrainConfig --------------------------------------------------------------------------------
def test_train_config_round_trips_through_yaml_and_json(tmp_path):
    cfg = TrainConfig(data="m", output_dir="r", learning_rate=5e-5, snr_gamma=5.0, gpus=2)
    (tmp_path / "t.yaml").write_text(yaml.safe_dump(cfg.to_dict()))
    (tmp_path / "t.json").write_text(cfg.to_json())
    assert TrainConfig.from_yaml(tmp_path / "t.yaml") == cfg == TrainConfig.from_yaml(tmp_path / "t.json")
    assert TrainConfig.from_yaml(tmp_path / "t.yaml", ["max_steps=9"]).max_steps == 9


def test_recipe_error_is_a_config_error():
    assert issubclass(RecipeError, ConfigError)
    assert str(RecipeError("r.yaml", ["seed: bad"])).startswith("invalid recipe r.yaml:")
    assert str(ConfigError("train config", ["seed: bad"])).startswith("invalid train config:")


# --- KEY=VALUE anywhere on the line -------------------------------------------------------------
def test_build_dataset_takes_overrides_after_options(tmp_path, sample_root, monkeypatch):
    from scr_ft.pipeline import build

    path = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root))
    args = parse_args(build_parser(), ["build-dataset", str(path), "seed=4", "--out", str(tmp_path / "m"),
                                       "sources.0.max_clips=1", "--workers", "0", "frames_per_clip=2"])
    assert args.overrides == ["seed=4", "sources.0.max_clips=1", "frames_per_clip=2"]
    built = []
    monkeypatch.setattr(build, "build_dataset", lambda recipe, out, executor, **kw: built.append((recipe, out, executor)))
    assert cli(["build-dataset", str(path), "--out", str(tmp_path / "m"), "--workers", "0", "--quiet",
                 "sources.0.max_clips=1", "frames_per_clip=2", "seed=4"]) == 0
    (recipe, out, executor), = built
    assert (recipe.seed, recipe.frames_per_clip, recipe.sources[0].max_clips) == (4, 2, 1)
    assert out == str(tmp_path / "m") and (executor.name, executor.workers) == ("local", 0)


def test_override_errors_exit_2_naming_the_key(tmp_path, sample_root, capsys):
    path = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root))
    assert cli(["build-dataset", str(path), "--out", str(tmp_path / "m"), "sed=4"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert str(path) in err and "sed: unknown key" in err and not (tmp_path / "m").exists()
    # a word that is neither an option nor KEY=VALUE
    assert cli(["build-dataset", path, "--out", tmp_path / "m", "extra"]) == 2
    assert "unrecognized arguments: extra" in capsys.readouterr().err
    assert cli(["inspect", tmp_path / "m", "samples=3"]) == 2  # a command that reads no config takes no overrides
    assert "takes no KEY=VALUE overrides" in capsys.readouterr().err


def test_train_precedence_file_then_overrides_then_flags(tmp_path):
    (tmp_path / "t.yaml").write_text("data: m\noutput_dir: r\nseed: 3\nmax_steps: 100\nlearning_rate: 1e-3\n")
    args = parse_args(build_parser(), ["train", "--config", str(tmp_path / "t.yaml"), "max_steps=7",
                                       "--learning-rate", "0.5", "learning_rate=0.1", "snr_gamma=5"])
    cfg = config_from_args(args)
    assert (cfg.seed, cfg.max_steps, cfg.learning_rate, cfg.snr_gamma) == (3, 7, 0.5, 5.0)


def test_train_override_errors_exit_2(tmp_path, capsys):
    rc = cli(["train", "--data", str(tmp_path / "none"), "--output-dir", str(tmp_path / "r"), "--cpu",
              "max_steps=0", "learnig_rate=1"])
    err = capsys.readouterr().err
    assert rc == EXIT_BAD_INPUT and "learnig_rate: unknown key" in err and not (tmp_path / "r").exists()


def test_probe_takes_config_file_and_overrides(tmp_path, capsys):
    path = tmp_path / "probe.yaml"
    path.write_text("suite: metaworld\nepochs: 30\nlr: 0.01\ntasks: [button-press-topdown]\n")
    args = parse_args(build_parser(), ["probe", "hidden=64", "--config", str(path), "--encoder", "state",
                                       "epochs=20", "--eval-every", "10"])
    with pytest.warns(FutureWarning, match=f"{path}.*lr is deprecated"):
        cfg = probe_config_from_args(args)
    assert (cfg.suite, cfg.epochs, cfg.hidden, cfg.eval_every, cfg.learning_rate, cfg.tasks) == \
        ("metaworld", 20, 64, 10, 0.01, ("button-press-topdown",))
    assert args.model == ""  # `hidden=64` was an override, not the MODEL
    assert cfg.history == ProbeConfig.for_suite("metaworld").history  # the rest: the suite's protocol
    path.write_text("epochs: lots\n")
    assert cli(["probe", "--config", str(path), "--encoder", "state", "horizon=-"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert str(path) in err and "epochs: expected an integer" in err and "horizon: expected an integer" in err


def test_probe_lr_flag_is_a_deprecated_alias():
    args = parse_args(build_parser(), ["probe", "--encoder", "state", "--lr", "0.03"])
    with pytest.warns(FutureWarning, match="--lr is deprecated"):
        assert probe_config_from_args(args).learning_rate == 0.03


# --- exit codes ---------------------------------------------------------------------------------
def test_exit_codes_bad_input_is_2(tmp_path, capsys):
    assert cli(["export", str(tmp_path / "no_run"), "--out", str(tmp_path / "out")]) == EXIT_BAD_INPUT
    assert "error:" in capsys.readouterr().err
    assert cli(["export"]) == EXIT_BAD_INPUT
    assert cli(["merge-manifests", str(tmp_path / "none")]) == EXIT_BAD_INPUT
    assert cli(["demo", "--recipe", str(tmp_path / "none.yaml")]) == EXIT_BAD_INPUT
    shutil.rmtree(tmp_path / "out", ignore_errors=True)


def test_exit_codes_internal_errors_keep_their_traceback(tmp_path, monkeypatch, sample_root):
    from scr_ft.pipeline import build

    def broken(*args, **kwargs):
        raise RuntimeError("a bug")

    monkeypatch.setattr(build, "build_dataset", broken)
    path = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root))
    with pytest.raises(RuntimeError, match="a bug"):  # not reported as bad input: Python exits 1
        cli(["build-dataset", str(path), "--out", str(tmp_path / "m")])
    assert cli(["train", "--no-such-flag"]) == EXIT_BAD_INPUT  # argparse's own exit


def test_probe_demos_per_task_old_flag_is_a_deprecated_alias():
    from scr_ft.commands.probe import demos_per_task

    assert demos_per_task(parse_args(build_parser(), ["probe-demos", "--out", "d", "--demos-per-task", "4"])) == 4
    args = parse_args(build_parser(), ["probe-demos", "--out", "d", "--per-task", "3"])
    with pytest.warns(FutureWarning, match="--per-task is deprecated"):
        assert demos_per_task(args) == 3
