"""Real 2-process gloo DDP runs through the user's entry point, and bit-identical resume.

All runs use the paper recipe's fast path (--cache-latents) and keep an EMA, so the resume check
covers the cache reader and the EMA state too; the image path is covered in-process.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from scr_ft.train.checkpoint import list_checkpoints


def _train(cwd: Path, data: Path, model: Path, out: str, *extra: str) -> subprocess.CompletedProcess:
    cmd = [
        sys.executable, "-m", "scr_ft.train", "--data", str(data), "--pretrained", str(model),
        "--output-dir", str(cwd / out), "--cpu", "--gpus", "2", "--batch-size", "8", "--micro-batch-size", "2",
        "--resolution", "64", "--num-workers", "1", "--checkpoint-every", "3", "--log-every", "1",
        "--report-to", "none", "--lr-warmup-steps", "2", "--shuffle-buffer", "8", "--cache-latents", "--ema",
        "--ema-decay", "0.9", *extra,
    ]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc


def _unet(ckpt: Path, sub: str = "unet") -> dict:
    return load_file(str(ckpt / sub / "diffusion_pytorch_model.safetensors"))


@pytest.fixture(scope="module")
def runs(tmp_path_factory, tiny_model, make_manifest):
    root = tmp_path_factory.mktemp("ddp")
    data = make_manifest(root / "m", [16, 16, 8])
    _train(root, data, tiny_model, "full", "--max-steps", "6")  # also builds the cache, on both ranks
    _train(root, data, tiny_model, "split", "--max-steps", "3")
    resumed = _train(root, data, tiny_model, "split", "--max-steps", "6", "--resume", "latest")
    return root, resumed


@pytest.mark.slow
def test_two_real_ddp_processes(runs):
    root, _ = runs
    derived = json.loads((root / "full" / "run.json").read_text())["derived"]
    assert derived["world_size"] == 2
    assert derived["grad_accum"] == 2  # 8 = 2 processes x micro-batch 2 x 2 accumulation steps
    assert sorted(p.name for p in (root / "full" / "logs").iterdir()) == ["rank_00000.log", "rank_00001.log"]
    ckpt = root / "full" / "checkpoint-6"
    assert sorted(p.name for p in (ckpt / "rng").iterdir()) == [
        "rank_00000.json", "rank_00000.safetensors", "rank_00001.json", "rank_00001.safetensors"]
    state = json.loads((ckpt / "trainer_state.json").read_text())
    assert state["world_size"] == 2 and state["samples_per_rank"] == 6 * 4


@pytest.mark.slow
def test_resume_is_bit_identical(runs):
    root, _ = runs
    full, split = _unet(root / "full" / "checkpoint-6"), _unet(root / "split" / "checkpoint-6")
    assert full.keys() == split.keys()
    different = [k for k in full if not (full[k] == split[k]).all()]
    assert not different, f"{len(different)} tensors differ after resume, e.g. {different[:3]}"
    # the training changed the weights at all (so the equality above is not vacuous)
    start = _unet(root / "split" / "checkpoint-3")
    assert any(not (start[k] == full[k]).all() for k in full)
    # the loss curve of the resumed run continues the uninterrupted one exactly
    read = lambda p: [(r["step"], r["loss"], r["lr"]) for r in map(json.loads, p.read_text().splitlines())]
    assert read(root / "full" / "metrics.jsonl") == read(root / "split" / "metrics.jsonl")
    assert [s for s, _ in list_checkpoints(root / "split")] == [3, 6]
    ema_full = _unet(root / "full" / "checkpoint-6", "unet_ema")
    ema_split = _unet(root / "split" / "checkpoint-6", "unet_ema")
    assert all(torch.equal(ema_full[k], ema_split[k]) for k in ema_full)  # the EMA resumes exactly too


@pytest.mark.slow
def test_checkpoint_unet_loads_with_diffusers(runs):
    from diffusers import UNet2DConditionModel

    root, _ = runs
    unet = UNet2DConditionModel.from_pretrained(root / "full" / "checkpoint-6", subfolder="unet")
    assert unet.config.down_block_types[-1] == "DownBlock2D"


@pytest.mark.slow
def test_ddp_builds_the_cache_on_every_rank(runs):
    root, _ = runs
    (cache,) = (root / "m" / "latent_cache").iterdir()
    assert sorted(p.name for p in cache.iterdir()) == [
        "cache.json", "shard-00000.safetensors", "shard-00001.safetensors", "shard-00002.safetensors"]
    rank1 = (root / "full" / "logs" / "rank_00001.log").read_text()
    assert "cached shard 2/3" in rank1  # rank 1 encoded its own shard (i % world == rank)
    assert json.loads((root / "full" / "run.json").read_text())["derived"]["cached_latents"] is True


@pytest.mark.slow
def test_a_diverged_multi_process_run_exits_3(tmp_path, tiny_model, make_manifest):
    """torchrun reports a failed rank as 1; the launcher turns rank 0's divergence back into 3."""
    data = make_manifest(tmp_path / "m", [8])
    cmd = [sys.executable, "-m", "scr_ft.train", "--data", str(data), "--pretrained", str(tiny_model),
           "--output-dir", str(tmp_path / "run"), "--cpu", "--gpus", "2", "--batch-size", "4",
           "--micro-batch-size", "2", "--resolution", "64", "--num-workers", "0", "--report-to", "none",
           "--max-steps", "4", "--learning-rate", "1e30"]  # Adam moves every weight by ~lr: step 2 is nan
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600, check=False)
    assert proc.returncode == 3, proc.stderr[-3000:]
    assert re.search(r"error: loss is (nan|inf) at step 2: stopped before applying the update", proc.stderr)
