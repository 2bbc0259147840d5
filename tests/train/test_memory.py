"""The micro-batch: the memory model that picks it on a GPU, and the out-of-memory back-off that
halves it in the first steps while the global batch stays the same."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from scr_ft.errors import ConfigError
from scr_ft.train import finetune
from scr_ft.train.config import TrainConfig, plan_batch
from scr_ft.train.errors import TrainingOutOfMemory
from scr_ft.train.memory import (
    GIB,
    CudaNormPolicy,
    MemoryModel,
    checkpointed_block_bytes,
    fitting_micro,
    saved_activation_bytes,
    unet_saved_bytes,
)
from tests.train.test_train_cpu import tiny_cfg

ROOT = Path(__file__).resolve().parents[2]


# -- measuring ---------------------------------------------------------------------------------------
def test_saved_bytes_count_each_activation_once_and_no_parameter():
    lin = torch.nn.Linear(16, 32)
    x = torch.randn(5, 16, requires_grad=True)
    # linear saves x (its weight is a parameter: not counted); relu saves its output; x*2 saves nothing
    got = saved_activation_bytes(lambda: torch.relu(lin(x * 2)).sum(), list(lin.parameters()))
    assert got.total == 5 * 16 * 4 + 5 * 32 * 4 and got.by_dtype == {"float32": got.total}
    # the same tensor saved by two ops is one allocation
    y = torch.randn(7, 8, requires_grad=True)
    assert saved_activation_bytes(lambda: (y * y).sum(), []).total == 7 * 8 * 4


def test_cuda_norm_policy_saves_norm_inputs_in_fp32_under_cpu_autocast():
    norm, conv = torch.nn.GroupNorm(2, 8), torch.nn.Conv2d(8, 8, 1)
    x = torch.randn(2, 8, 4, 4, requires_grad=True)
    params = [*norm.parameters(), *conv.parameters()]

    def forward():  # the norm gets the conv's bf16 output, as in a ResNet block
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return conv(torch.nn.functional.silu(norm(conv(x))))

    plain = saved_activation_bytes(forward, params).by_dtype
    with CudaNormPolicy():
        policy = saved_activation_bytes(forward, params).by_dtype
    assert "float32" in policy and policy.get("float32", 0) > plain.get("float32", 0)


def test_checkpointed_blocks_hold_less_than_the_whole_forward(tiny_model):
    from diffusers import UNet2DConditionModel

    unet = UNet2DConditionModel.from_pretrained(tiny_model, subfolder="unet").train()
    x, t = torch.randn(2, 4, 8, 8), torch.tensor([1, 500])
    text = torch.randn(2, 77, unet.config.cross_attention_dim)
    params = list(unet.parameters())
    plain = saved_activation_bytes(lambda: unet(x, t, text).sample, params).total
    unet.enable_gradient_checkpointing()
    ckpt = saved_activation_bytes(lambda: unet(x, t, text).sample, params).total
    unet.disable_gradient_checkpointing()
    blocks = checkpointed_block_bytes(unet, lambda: unet(x, t, text).sample)
    assert len(blocks) > 2 and 0 < max(blocks) < plain and 0 < ckpt < plain / 2, (blocks, ckpt, plain)
    assert sum(blocks) < plain  # the blocks are part of the forward
    assert not unet.is_gradient_checkpointing  # left as it was found


@pytest.mark.parametrize("precision", ["bf16", "no"])
def test_fake_tensors_save_what_real_tensors_save(tiny_model, precision):
    """bench/train_memory.py measures the full-size U-Net on fake tensors (no arithmetic): on the
    tiny U-Net the bytes equal a real forward's, with and without checkpointing."""
    from diffusers import UNet2DConditionModel
    from torch._subclasses.fake_tensor import FakeTensorMode

    def measure():
        torch.manual_seed(0)
        unet = UNet2DConditionModel.from_config(UNet2DConditionModel.load_config(tiny_model, subfolder="unet"))
        unet.train()
        return [(b.total, b.by_dtype) for b in (unet_saved_bytes(unet, precision, m, 8, c)
                                                 for m in (1, 2) for c in (False, True))]

    real = measure()
    with FakeTensorMode():
        fake = measure()
    assert fake == real and real[0][0] > 0


# -- the model ---------------------------------------------------------------------------------------
def test_largest_micro_is_the_last_that_fits_the_budget():
    model = MemoryModel(params=10**8, activations_per_image=60 * 2**20, fixed_bytes=2 * 10**8)
    free = 8 * GIB
    m = model.largest_micro(free)
    budget = free * 0.9 - 1.5 * GIB
    assert model.bytes_at(m) <= budget < model.bytes_at(m + 1)
    assert model.largest_micro(int(model.static_bytes)) == 0  # weights alone: nothing fits


def test_sd15_micro_batches_follow_the_card_and_checkpointing():
    fits = {gb: (fitting_micro(gb * 10**9, "bf16", False), fitting_micro(gb * 10**9, "bf16", True))
            for gb in (24, 40, 48, 80)}
    for plain, ckpt in fits.values():
        assert 0 < plain < ckpt
    assert [f[0] for f in fits.values()] == sorted(f[0] for f in fits.values())
    assert fitting_micro(16 * 10**9, "bf16", False) < fits[24][0]
    assert fitting_micro(40 * 10**9, "no", False) < fits[40][0]  # fp32 activations are bigger
    assert fitting_micro(40 * 10**9, "bf16", False, resolution=512) < fits[40][0] // 3


def test_docs_table_is_the_models_output():
    """docs/training.md's card table is what fitting_micro says (rerun bench/train_memory.py and
    update both when the measurement changes)."""
    text = (ROOT / "docs" / "training.md").read_text()
    rows = re.findall(r"^\| (\d+) GB \| (\d+) \| (\d+) \| (\d+) \| (\d+) \|", text, re.MULTILINE)
    assert [int(r[0]) for r in rows] == [24, 40, 48, 80], rows
    for gb, *cells in rows:
        free = int(gb) * 10**9
        want = [fitting_micro(free, p, c) for p in ("bf16", "no") for c in (False, True)]
        assert [int(c) for c in cells] == want, (gb, cells, want)


def test_plan_takes_the_largest_divisor_that_fits_and_says_why():
    cfg = TrainConfig(batch_size=512)
    plan = plan_batch(cfg, 2, on_gpu=True, fits=40)
    assert (plan.micro_batch, plan.grad_accum, plan.global_batch, plan.reason) == (32, 8, 512, "model")
    assert plan_batch(cfg, 2, on_gpu=False).reason == "cpu cap"
    assert plan_batch(TrainConfig(micro_batch_size=16), 2, on_gpu=True, fits=4).reason == "user"
    with pytest.raises(ConfigError, match="fits no image on this GPU"):
        plan_batch(cfg, 2, on_gpu=True, fits=0)
    assert plan.halved().__dict__ == {"world_size": 2, "micro_batch": 16, "grad_accum": 16, "reason": "back-off"}
    odd = plan_batch(TrainConfig(batch_size=12, micro_batch_size=3), 1, on_gpu=True)
    assert (odd.halved().micro_batch, odd.halved().grad_accum) == (1, 12)


def test_on_cuda_the_micro_batch_is_the_models_fit_in_the_free_memory(monkeypatch):
    """Trainer._plan_micro_batch on a (pretended) 24 GB card with the full-size U-Net's parameter
    count: the plan's micro-batch is the largest divisor the model fits and run.json's memory record
    says so; the U-Net's weights already on the card count as free for the model."""
    from types import SimpleNamespace

    from scr_ft.train.memory import SD15_PARAMS, sd15_memory_model

    unet = torch.nn.Module()
    unet.w = torch.nn.Parameter(torch.empty(SD15_PARAMS, device="meta"))  # counted, never allocated
    free = 24 * 10**9 - 4 * SD15_PARAMS  # the fp32 weights are on the card already
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda device=None: (free, 24 * 10**9))
    got = {}
    for ckpt in (False, True):
        stub = SimpleNamespace(cfg=TrainConfig(batch_size=512, gradient_checkpointing=ckpt), world=1, unet=unet,
                               device=torch.device("cuda", 0), acc=SimpleNamespace(mixed_precision="bf16"))
        plan, memory = finetune.Trainer._plan_micro_batch(stub)
        fits = fitting_micro(24 * 10**9, "bf16", ckpt)
        want = max(d for d in range(1, fits + 1) if 512 % d == 0)
        assert (plan.micro_batch, plan.grad_accum, plan.reason) == (want, 512 // want, "model")
        assert memory == {"free_gib": round(free / GIB, 2), "total_gib": round(24 * 10**9 / GIB, 2), "model_fits": fits,
                          "model_estimate_gib": round(sd15_memory_model("bf16", ckpt).bytes_at(want) / GIB, 2)}
        got[ckpt] = plan.micro_batch
    assert got[False] < got[True]
    # a micro-batch the user sets is theirs: no memory record
    stub.cfg = TrainConfig(batch_size=512, micro_batch_size=4)
    plan, memory = finetune.Trainer._plan_micro_batch(stub)
    assert (plan.micro_batch, plan.reason, memory) == (4, "user", None)


# -- the back-off ------------------------------------------------------------------------------------
def _oom_above(k: int, monkeypatch, calls: list[int] | None = None):
    """denoising_loss raises CUDA's out-of-memory error for micro-batches above k."""
    real = finetune.denoising_loss

    def loss(unet, sched, latents, *args, **kwargs):
        if calls is not None:
            calls.append(latents.shape[0])
        if latents.shape[0] > k:
            raise torch.cuda.OutOfMemoryError(f"CUDA out of memory. Tried to allocate {latents.shape[0]} GiB")
        return real(unet, sched, latents, *args, **kwargs)

    monkeypatch.setattr(finetune, "denoising_loss", loss)


def _weights(run: Path, step: int) -> dict:
    return load_file(str(run / f"checkpoint-{step}" / "unet" / "diffusion_pytorch_model.safetensors"))


def test_out_of_memory_halves_the_micro_batch_keeps_the_global_batch_and_says_so(
        tmp_path, tiny_model, manifest, run_trainer, monkeypatch):
    calls: list[int] = []
    _oom_above(2, monkeypatch, calls)
    run = tmp_path / "run"
    trainer = run_trainer(tiny_cfg(manifest, tiny_model, run, max_steps=2, checkpoint_every=2))  # CPU: micro 8
    assert calls[:3] == [8, 4, 2] and set(calls[3:]) == {2}  # 8 and 4 failed once each, then 4 x 2 per step
    assert len(calls) == 2 + 4 * 2
    derived = json.loads((run / "run.json").read_text())["derived"]
    assert (derived["micro_batch"], derived["grad_accum"], derived["global_batch"]) == (2, 4, 8)
    assert derived["micro_batch_reason"] == "back-off"
    assert [(b["step"], b["from"], b["to"], b["grad_accum"], b["chosen_by"]) for b in derived["back_offs"]] == [
        (1, 8, 4, 2, "cpu cap"), (1, 4, 2, 4, "back-off")]
    assert "OutOfMemoryError: CUDA out of memory" in derived["back_offs"][0]["error"]
    assert trainer.plan.global_batch == 8
    state = json.loads((run / "checkpoint-2" / "trainer_state.json").read_text())
    assert (state["samples_per_rank"], state["micro_batch"], state["grad_accum"]) == (2 * 8, 2, 4)
    # the same training as a run that asked for micro-batch 2 from the start: same rows, noise, weights
    monkeypatch.setattr(finetune, "denoising_loss", _real_loss())
    ref = tmp_path / "ref"
    run_trainer(tiny_cfg(manifest, tiny_model, ref, max_steps=2, checkpoint_every=2, micro_batch_size=2))
    a, b = _weights(run, 2), _weights(ref, 2)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert json.loads((ref / "run.json").read_text())["derived"]["micro_batch_reason"] == "user"


def _real_loss():
    from scr_ft.train.objective import denoising_loss

    return denoising_loss


def test_out_of_memory_at_micro_batch_one_or_after_the_first_steps_stops_with_advice(
        tmp_path, tiny_model, manifest, monkeypatch):
    _oom_above(0, monkeypatch)
    trainer = finetune.Trainer(tiny_cfg(manifest, tiny_model, tmp_path / "a", max_steps=2, batch_size=2))
    trainer.setup()
    try:
        with pytest.raises(TrainingOutOfMemory, match="micro-batch 1.*--gradient-checkpointing"):
            trainer.train()
    finally:
        trainer.cleanup()
    # past the first steps an out-of-memory error is not a sizing problem: it is raised as it is
    steps = {"n": 0}
    real = _real_loss()

    def late(unet, sched, latents, *args, **kwargs):
        steps["n"] += 1
        if steps["n"] > finetune.BACKOFF_STEPS:
            raise torch.cuda.OutOfMemoryError("CUDA out of memory (late)")
        return real(unet, sched, latents, *args, **kwargs)

    monkeypatch.setattr(finetune, "denoising_loss", late)
    trainer = finetune.Trainer(tiny_cfg(manifest, tiny_model, tmp_path / "b", max_steps=5))
    trainer.setup()
    try:
        with pytest.raises(torch.cuda.OutOfMemoryError, match="late"):
            trainer.train()
    finally:
        trainer.cleanup()
    assert trainer.back_offs == []
