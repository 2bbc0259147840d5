"""Clear errors before any model is loaded; the typed config and its CLI."""

from __future__ import annotations

import argparse

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from scr_ft.commands import train as train_cli
from scr_ft.errors import ConfigError
from scr_ft.manifest.writer import finalize
from scr_ft.train.config import TrainConfig, plan_batch
from scr_ft.train.distributed import check_world_size
from scr_ft.train.errors import LaunchError
from scr_ft.train.launch import resolve_processes
from tests.conftest import cli


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scr-ft")
    train_cli.register(parser.add_subparsers(dest="command", required=True))
    return parser


def _train(tmp_path, data, model, *extra) -> int:
    return cli(["train", "--data", data, "--pretrained", model, "--output-dir", tmp_path / "run", "--cpu",
                "--report-to", "none", *extra])


def test_missing_data_folder(tmp_path, tiny_model, capsys):
    assert _train(tmp_path, tmp_path / "nope", tiny_model) == 2
    err = capsys.readouterr().err
    assert "--data" in err and "no such folder" in err and "build-dataset" in err


def test_incomplete_manifest(tmp_path, tiny_model, capsys):
    (tmp_path / "half").mkdir()
    assert _train(tmp_path, tmp_path / "half", tiny_model) == 2
    assert "not a complete manifest" in capsys.readouterr().err


def test_empty_manifest(tmp_path, tiny_model, capsys):
    root = tmp_path / "empty"
    root.mkdir()
    finalize(root, 0, info={})
    assert _train(tmp_path, root, tiny_model) == 2
    assert "0 rows" in capsys.readouterr().err


@pytest.mark.parametrize("bad", ["missing", "wrong_type"])
def test_wrong_schema(tmp_path, tiny_model, capsys, bad, make_manifest):
    root = make_manifest(tmp_path / "m", [4])
    shard = root / "shards" / "shard-00000.parquet"
    table = pq.read_table(shard)
    if bad == "missing":
        table = table.drop(["image"])
    else:
        table = table.set_column(table.schema.get_field_index("caption"), "caption", pa.array(range(4)))
    pq.write_table(table, shard)
    assert _train(tmp_path, root, tiny_model) == 2
    err = capsys.readouterr().err
    assert "training schema" in err and ("'image' is missing" in err if bad == "missing" else "'caption' has type int64" in err)


def test_bad_pretrained_folder(tmp_path, manifest, capsys):
    (tmp_path / "pipe").mkdir()
    assert _train(tmp_path, manifest, tmp_path / "pipe") == 2
    assert "not a complete diffusers folder" in capsys.readouterr().err


def test_no_gpu_without_cpu_flag(monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "device_count", lambda: 0)
    with pytest.raises(LaunchError, match="no CUDA device.*--cpu"):
        resolve_processes(TrainConfig(data="d", output_dir="o", gpus=2))
    assert resolve_processes(TrainConfig(data="d", output_dir="o", gpus=2, cpu=True)) == 2


def test_world_size_trap_is_caught():
    check_world_size(2, 2, 2)
    with pytest.raises(LaunchError, match="joined a group of 1"):
        check_world_size(2, 2, 1)  # `accelerate launch --multi_gpu` without CUDA: two rank-0 runs
    with pytest.raises(LaunchError):
        check_world_size(2, 1, 1)  # `accelerate launch --cpu --num_processes 2`: one process


def test_paper_defaults():
    cfg = TrainConfig()
    assert (cfg.max_steps, cfg.batch_size, cfg.learning_rate) == (5000, 512, 1e-4)
    assert cfg.resolution is None and not cfg.allow_resize  # the manifest's image_size (the paper's mix: 256)
    assert cfg.pretrained == "stable-diffusion-v1-5/stable-diffusion-v1-5"
    assert not (cfg.ema or cfg.snr_gamma or cfg.noise_offset or cfg.gradient_checkpointing)
    assert cfg.cache_latents  # the fast path is the default: the VAE and CLIP run once per row


def test_validate_names_every_bad_key():
    cfg = TrainConfig(data="d", output_dir="o", max_steps=0, resolution=100, lr_scheduler="step", learning_rate=-1,
                      cache_dir="c", cache_latents=False)
    with pytest.raises(ConfigError) as e:
        cfg.validate()
    text = str(e.value)
    for key in ("max_steps", "resolution: must be a multiple of 8", "lr_scheduler", "learning_rate",
                "cache_dir: set but cache_latents is off"):
        assert key in text
    assert cfg.max_steps == 0  # validate changes nothing


def test_unknown_yaml_key(tmp_path):
    path = tmp_path / "r.yaml"
    path.write_text("max_steps: 10\nlearning_rte: 0.1\n")
    with pytest.raises(ConfigError, match="learning_rte: unknown key"):
        TrainConfig.from_yaml(path)


def test_batch_plan():
    cfg = TrainConfig()
    assert plan_batch(cfg, 2, on_gpu=True, fits=64).__dict__ == {"world_size": 2, "micro_batch": 64, "grad_accum": 4,
                                                                  "reason": "model"}
    plan = plan_batch(TrainConfig(micro_batch_size=128), 2, on_gpu=True)
    assert (plan.micro_batch, plan.grad_accum, plan.global_batch) == (128, 2, 512)
    with pytest.raises(ConfigError, match="micro_batch_size: 48 must divide the per-process batch 256"):
        plan_batch(TrainConfig(micro_batch_size=48), 2, on_gpu=True)
    with pytest.raises(ConfigError, match="batch_size"):
        plan_batch(TrainConfig(batch_size=512), 3, on_gpu=True)


def test_cli_flags_yaml_and_help(tmp_path, capsys):
    path = tmp_path / "r.yaml"
    path.write_text("max_steps: 10\nlearning_rate: 0.5\n")
    args = _parser().parse_args(["train", "--config", str(path), "--learning-rate", "0.25", "--ema",
                                 "--checkpoints-total-limit", "none", "--data", "d", "--output-dir", "o"])
    cfg = train_cli.config_from_args(args)
    assert (cfg.max_steps, cfg.learning_rate, cfg.ema, cfg.checkpoints_total_limit) == (10, 0.25, True, None)
    assert cfg.batch_size == 512 and cfg.cache_latents
    opt_out = _parser().parse_args(["train", "--no-cache-latents", "--data", "d", "--output-dir", "o"])
    assert train_cli.config_from_args(opt_out).cache_latents is False
    assert cli(["train", "--help"]) == 0
    out = capsys.readouterr().out
    assert "GLOBAL batch" in out and "(default: 512)" in out and "--no-cache-latents" in out


def test_missing_tensorboard_is_named(monkeypatch):
    import importlib.util

    from scr_ft.train.launch import check_tracker

    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    with pytest.raises(LaunchError, match=r"scr-ft\[train\].*--report-to none"):
        check_tracker(TrainConfig(report_to="tensorboard"))
    check_tracker(TrainConfig(report_to="none"))


def test_the_ranks_config_is_read_through_the_same_checks_as_config(tmp_path):
    """`--from-config` (the JSON `--gpus N` hands its ranks) goes through TrainConfig.load, as `--config` does."""
    good = tmp_path / "train.json"
    good.write_text(TrainConfig(data="m", output_dir="r", max_steps=7).to_json())
    args = argparse.Namespace(from_config=str(good))
    assert train_cli.config_from_args(args) == TrainConfig.load(good) and TrainConfig.load(good).max_steps == 7
    bad = tmp_path / "bad.json"
    bad.write_bytes(b'{"data": "\xff"}')
    with pytest.raises(ConfigError, match="not UTF-8"):
        train_cli.config_from_args(argparse.Namespace(from_config=str(bad)))
