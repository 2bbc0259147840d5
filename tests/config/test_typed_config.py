"""One typed-config base (`scr_ft.config.typed.TypedConfig`) for every config class, and the command-line
flags generated from it."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

from scr_ft.cli import build_parser
from scr_ft.commands.reproduce import MiniConfig
from scr_ft.config.parse import parse_args
from scr_ft.config.typed import TypedConfig
from scr_ft.encoder.config import EncoderConfig
from scr_ft.errors import ConfigError
from scr_ft.probe.config import ProbeConfig
from scr_ft.probe.envs.demos import DemoConfig
from scr_ft.train.config import TrainConfig

CONFIGS = (TrainConfig, EncoderConfig, ProbeConfig, DemoConfig, MiniConfig)
# the command whose flags each config generates
COMMANDS = {TrainConfig: ["train"], ProbeConfig: ["probe"], DemoConfig: ["probe-demos", "--out", "d"],
            MiniConfig: ["reproduce", "out", "--mini"]}


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_config_classes_share_one_round_trip(cls, tmp_path):
    assert issubclass(cls, TypedConfig) and dataclasses.is_dataclass(cls)
    for name in ("from_dict", "to_dict", "save", "load", "validate"):
        assert name not in vars(cls), f"{cls.__name__} re-wraps {name}: the base has it"
    cfg = cls()
    assert cls.from_dict(cfg.to_dict()) == cfg
    assert cls.load(cfg.save(tmp_path / "cfg.json")) == cfg
    with pytest.raises(ConfigError, match=f"invalid {cls.config_name}:\n  - no_such_key: unknown key"):
        cls.from_dict({"no_such_key": 1})


def test_validate_names_the_config_and_every_problem():
    with pytest.raises(ConfigError) as e:
        DemoConfig(tasks=("no_task",), cameras=(), per_task=0, image_size=8).validate()
    assert e.value.source == "demo config"
    assert [p.split(":")[0] for p in e.value.problems] == ["tasks", "per_task", "image_size"]
    assert isinstance(e.value, ValueError)  # callers that caught the old ValueError still do


def _flags(command: str) -> set[str]:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return {s for a in sub.choices[command]._actions for s in a.option_strings}


@pytest.mark.parametrize("cls", list(COMMANDS), ids=lambda c: c.__name__)
def test_every_field_is_a_flag_of_its_command(cls):
    flags = _flags(COMMANDS[cls][0])
    for f in cls.cli_fields():
        assert (f.metadata.get("flag") or "--" + f.name.replace("_", "-")) in flags, f.name
    left_out = {f.name for f in dataclasses.fields(cls)} - {f.name for f in cls.cli_fields()}
    assert left_out <= {"probe_overrides"}  # a mapping: --tasks sets it


def _given(cls, *words):
    return cls.given(parse_args(build_parser(), [*COMMANDS[cls], *words]))


def test_generated_flags_parse_into_fields():
    from scr_ft.commands.probe import probe_config_from_args

    args = parse_args(build_parser(), ["probe", "--encoder", "state", "--hidden", "64", "--history", "3",
                                       "--seeds", "2", "--tasks", "light_on,knob_on", "--cameras", "left"])
    cfg = probe_config_from_args(args)  # fields that had no flag before have one now
    assert (cfg.hidden, cfg.history, cfg.seeds, cfg.tasks, cfg.cameras) == (64, 3, (0, 1), ("light_on", "knob_on"),
                                                                          ("left",))
    assert _given(DemoConfig, "--demos-per-task", "4", "--cameras", "", "--seed-base", "7") == {
        "per_task": 4, "cameras": (), "seed_base": 7}  # '' is no camera, not the suite's default
    given = _given(MiniConfig, "--train-demos", "5", "--train-tasks", "light_on", "--no-resume", "--tasks", "knob_on")
    assert given == {"train_demos_per_task": 5, "train_tasks": ("light_on",), "resume": False}  # --tasks: the probe's
    assert _given(TrainConfig, "--gpus", "none", "--no-cache-latents", "--learning-rate", "1e-5") == {
        "gpus": None, "cache_latents": False, "learning_rate": 1e-5}
    assert _given(TrainConfig) == {}  # a flag not given is not set: files and protocols below it stay


def test_a_bad_flag_value_exits_2_naming_the_flag(capsys):
    with pytest.raises(SystemExit) as e:
        parse_args(build_parser(), ["probe", "--hidden", "wide"])
    assert e.value.code == 2 and "--hidden: invalid int value: 'wide'" in capsys.readouterr().err


def test_choices_holding_a_comma_are_listed_apart_in_help(capsys):
    # --report-to's choices include "tensorboard,wandb": a comma-joined list would read as five choices
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--help"])
    out = capsys.readouterr().out
    assert "{tensorboard|wandb|tensorboard,wandb|none}" in out
    assert "--lr-scheduler {constant,linear,cosine}" in out  # ordinary choices keep the comma list
