"""GPU path (skipped without CUDA): bf16 autocast, fused AdamW, cached latents, on the tiny model."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from scr_ft.train.config import TrainConfig
from scr_ft.train.launch import run_train

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]


@torch.no_grad()
def fixed_batch(model_dir: Path, manifest: Path, device: torch.device, rows: int = 8):
    """Latents and text states of the manifest's first rows, made here (not by the code under test)."""
    from scr_ft.manifest import Manifest
    from scr_ft.train.components import load_frozen

    frozen = load_frozen(str(model_dir), device)
    table = Manifest(manifest).read_shard(0, ["image", "caption"]).to_pylist()[:rows]
    rgb = [cv2.imdecode(np.frombuffer(r["image"], np.uint8), cv2.IMREAD_COLOR)[..., ::-1] for r in table]
    pixels = torch.from_numpy(np.stack(rgb).copy()).permute(0, 3, 1, 2).float().div(127.5).sub(1).to(device)
    ids = frozen.tokenizer([r["caption"] for r in table], padding="max_length", max_length=77, truncation=True,
                           return_tensors="pt").input_ids.to(device)
    latents = frozen.vae.encode(pixels).latent_dist.mean * frozen.vae.config.scaling_factor
    return latents, frozen.text_encoder(ids)[0]


@torch.no_grad()
def fixed_loss(unet, sched, latents, text, bf16: bool = False) -> float:
    """The denoising loss with fixed noise and timesteps (4 draws): comparable across weights and precisions."""
    from scr_ft.train.objective import denoising_loss

    total = 0.0
    for i in range(4):
        gen = torch.Generator(device=latents.device).manual_seed(100 + i)
        with torch.autocast(latents.device.type, dtype=torch.bfloat16, enabled=bf16):
            total += denoising_loss(unet.eval(), sched, latents, text, gen).item()
    return total / 4


def check_bf16_cached_run(tmp_path: Path, tiny_model: Path, make_manifest, device: torch.device) -> None:
    """20 steps at lr 1e-3 with cached latents: the fixed-batch loss falls, bf16 tracks fp32 on that batch."""
    from diffusers import UNet2DConditionModel

    from scr_ft.train.components import load_noise_scheduler

    data = make_manifest(tmp_path / "m", [16, 16])
    cfg = TrainConfig(data=str(data), pretrained=str(tiny_model), output_dir=str(tmp_path / "run"), gpus=1,
                      batch_size=8, resolution=64, num_workers=2, log_every=1, report_to="none", max_steps=20,
                      learning_rate=1e-3, checkpoint_every=20, cache_latents=True, cpu=device.type == "cpu")
    assert run_train(cfg) == 0
    run = json.loads((tmp_path / "run" / "run.json").read_text())["derived"]
    bf16 = device.type == "cuda" and torch.cuda.is_bf16_supported()
    if device.type == "cuda":
        assert run["mixed_precision"] == ("bf16" if bf16 else "no")
    assert (data / "latent_cache").is_dir()  # trained on the cache, not on pixels
    logged = [json.loads(line)["loss"] for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert len(logged) == 20 and all(math.isfinite(v) for v in logged)

    sched = load_noise_scheduler(str(tiny_model))
    latents, text = fixed_batch(tiny_model, data, device)
    base = UNet2DConditionModel.from_pretrained(tiny_model, subfolder="unet").to(device)
    trained = UNet2DConditionModel.from_pretrained(tmp_path / "run" / "checkpoint-20", subfolder="unet").to(device)
    changed = [n for (n, a), b in zip(base.state_dict().items(), trained.state_dict().values()) if not torch.equal(a, b)]
    assert len(changed) > 0.9 * len(base.state_dict()), f"only {len(changed)} tensors moved"
    before, after = fixed_loss(base, sched, latents, text), fixed_loss(trained, sched, latents, text)
    print(f"fixed-batch denoising loss on {device}: {before:.4f} -> {after:.4f}")
    assert after < 0.8 * before, (before, after)
    # bf16 autocast on the same batch, noise and timesteps: close to fp32, yet really computed in bf16
    low = fixed_loss(trained, sched, latents, text, bf16=True)
    assert low == pytest.approx(after, rel=0.05) and low != after, (low, after)


def test_bf16_cached_run_on_gpu(tmp_path, tiny_model, make_manifest):
    check_bf16_cached_run(tmp_path, tiny_model, make_manifest, torch.device("cuda"))
