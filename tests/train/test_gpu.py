"""GPU path (skipped without CUDA): bf16 autocast, fused AdamW, cached latents, on the tiny model."""

from __future__ import annotations

import json
import math

import pytest
import torch

from scr_ft.train.config import TrainConfig
from scr_ft.train.launch import run_train

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]


def test_bf16_cached_run_on_gpu(tmp_path, tiny_model, make_manifest):
    data = make_manifest(tmp_path / "m", [16, 16])
    cfg = TrainConfig(data=str(data), pretrained=str(tiny_model), output_dir=str(tmp_path / "run"), gpus=1,
                      batch_size=8, resolution=64, num_workers=2, log_every=1, report_to="none", max_steps=3,
                      cache_latents=True)
    assert run_train(cfg) == 0
    run = json.loads((tmp_path / "run" / "run.json").read_text())["derived"]
    assert run["mixed_precision"] == ("bf16" if torch.cuda.is_bf16_supported() else "no")
    losses = [json.loads(line)["loss"] for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert len(losses) == 3 and all(math.isfinite(v) for v in losses)
