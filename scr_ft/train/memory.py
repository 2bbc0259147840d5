"""GPU memory of one training process, and the largest micro-batch that fits a card.

The model (bytes, P = trainable U-Net parameters):
    static    = 4P weights (fp32 masters: accelerate's bf16/fp16 keep them) + 4P gradients
                + 8P AdamW moments (+ 4P with --ema)
    per step  = what autograd saves that does not grow with the batch (autocast's bf16 weight
                copies: 2P without checkpointing)
                + micro x saved activations per image
                + with checkpointing, the largest checkpointed block's activations (recomputed
                  in backward, alive one block at a time)
The activation figures were measured on CPU with `bench/train_memory.py` (saved-tensor hooks on
the full-size SD-1.5 U-Net, random init, 256 px = 32x32 latents, SDPA attention); they scale
with the latent area. This is a model until `bench/gpu_check.sh` measures a card: kernels'
workspaces, the CUDA context and allocator fragmentation are what the margin is for, and an
out-of-memory error in the first steps halves the micro-batch anyway (finetune.py).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from ..types import PAPER_IMAGE_SIZE

GIB = 1024**3
SD15_PARAMS = 859_520_964
# Measured by `bench/train_memory.py` (torch 2.13, diffusers 0.43, 256 px, micro-batch 1 and 2, CUDA's
# autocast policy for the norms): bytes saved for backward as (per image, fixed), by precision, for
# a plain forward, a gradient-checkpointed one, and the checkpointed blocks' recompute (the largest
# per-image and the largest fixed part over the blocks: an upper bound on any one block).
# "fixed" is mostly autocast's bf16 weight copies (2P without checkpointing).
MEASURED_RESOLUTION = 256  # the side SD15_ACTIVATIONS_256 was measured at; activations scale with its area
SD15_ACTIVATIONS_256: dict[str, dict[str, tuple[int, int]]] = {
    "bf16": {"plain": (317148160, 1678996480), "checkpointing": (46135680, 220206080), "block": (22052096, 98304000)},
    "no": {"plain": (473820032, 0), "checkpointing": (77530112, 0), "block": (37223936, 0)},
}
# what is kept free of the model's estimate: a fraction of the card and a fixed amount
MARGIN_FRACTION = 0.10
MARGIN_BYTES = int(1.5 * GIB)


@dataclass(frozen=True)
class MemoryModel:
    params: int
    activations_per_image: int  # saved for backward (with checkpointing: plus one block's recompute)
    fixed_bytes: int  # saved whatever the micro-batch: autocast's weight copies
    ema: bool = False

    @property
    def static_bytes(self) -> int:
        return (16 + (4 if self.ema else 0)) * self.params

    def bytes_at(self, micro: int) -> int:
        return self.static_bytes + self.fixed_bytes + micro * self.activations_per_image

    def largest_micro(self, free_bytes: int, limit: int = 4096) -> int:
        """The largest micro-batch (up to `limit`) whose estimate fits `free_bytes` less the margin; 0: none."""
        budget = free_bytes * (1 - MARGIN_FRACTION) - MARGIN_BYTES - self.static_bytes - self.fixed_bytes
        if budget < self.activations_per_image:
            return 0
        return int(min(limit, budget // self.activations_per_image))


def memory_model(figures: dict[str, tuple[int, int]], checkpointing: bool, params: int, area_scale: float = 1.0,
                 ema: bool = False) -> MemoryModel:
    """The model from one precision's measured figures (see SD15_ACTIVATIONS_256)."""
    per_image, fixed = figures["checkpointing" if checkpointing else "plain"]
    if checkpointing:  # one block's recompute is alive at a time in backward
        per_image, fixed = per_image + figures["block"][0], fixed + figures["block"][1]
    return MemoryModel(params=params, activations_per_image=round(per_image * area_scale), fixed_bytes=fixed,
                       ema=ema)


def sd15_memory_model(precision: str, checkpointing: bool, resolution: int = PAPER_IMAGE_SIZE,
                      params: int = SD15_PARAMS, ema: bool = False) -> MemoryModel:
    """The model for an SD-1.5 U-Net (activations scale with the latent area); another U-Net's
    activations are scaled by its parameter count (a rough guess: the back-off corrects it)."""
    figures = SD15_ACTIVATIONS_256["no" if precision == "no" else "bf16"]  # fp16 saves what bf16 saves
    size = params / SD15_PARAMS
    scaled = {k: (v[0] * size, round(v[1] * size)) for k, v in figures.items()}
    return memory_model(scaled, checkpointing, params, (resolution / MEASURED_RESOLUTION) ** 2, ema)


def fitting_micro(free_bytes: int, precision: str, checkpointing: bool, resolution: int = PAPER_IMAGE_SIZE,
                  params: int = SD15_PARAMS, ema: bool = False) -> int:
    """The largest micro-batch the model fits in `free_bytes` (the card's free memory before the
    U-Net is placed on it); 0: not even one image."""
    return sd15_memory_model(precision, checkpointing, resolution, params, ema).largest_micro(free_bytes)


# -- measuring (bench/train_memory.py, and the tests on a tiny U-Net) ------------------------------
class CudaNormPolicy(torch.overrides.TorchFunctionMode):
    """Under CPU autocast, run group_norm and layer_norm in fp32 as CUDA's autocast does (CPU's runs
    them in bf16), so a CPU measurement saves what a CUDA bf16 step saves around the norms."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in (torch.nn.functional.group_norm, torch.nn.functional.layer_norm) and args \
                and torch.is_autocast_enabled("cpu"):
            args = (args[0].float(), *args[1:])
            with torch.autocast("cpu", enabled=False):
                return func(*args, **kwargs)
        return func(*args, **kwargs)


def _storage_key(t: torch.Tensor) -> int:
    # the storage's identity (its StorageImpl), the same for views; also valid for fake tensors,
    # which have no data pointer
    return t.untyped_storage()._cdata


@dataclass
class SavedBytes:
    total: int = 0  # bytes of distinct non-parameter storages saved for backward
    by_dtype: dict[str, int] | None = None


def saved_activation_bytes(forward: Callable[[], Any], params: list[torch.Tensor]) -> SavedBytes:
    """Bytes that autograd keeps for backward while `forward()` runs: every distinct storage
    packed by a saved-tensor hook, parameters excluded (they are counted as weights).

    Storages are counted once however many ops save them (a tensor saved by two ops, or views of
    one buffer, is one allocation).
    """
    param_ptrs = {_storage_key(p) for p in params}
    seen: dict[int, tuple[int, str]] = {}

    def pack(t: torch.Tensor):
        s = t.untyped_storage()
        ptr = _storage_key(t)
        if ptr not in param_ptrs and ptr not in seen:
            seen[ptr] = (s.nbytes(), str(t.dtype).removeprefix("torch."))
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = forward()
    del out
    by_dtype: dict[str, int] = {}
    for nbytes, dtype in seen.values():
        by_dtype[dtype] = by_dtype.get(dtype, 0) + nbytes
    return SavedBytes(total=sum(by_dtype.values()), by_dtype=by_dtype)


def checkpointed_block_bytes(unet, forward: Callable[[], Any]) -> list[int]:
    """The bytes each gradient-checkpointed block saves in a plain forward, in call order: what
    checkpointing recomputes in backward, one block at a time. diffusers calls a recording function
    in place of torch's checkpoint for every block it would checkpoint; the function runs the block
    plainly and counts what it saves."""
    param_ptrs = {_storage_key(p) for p in unet.parameters()}
    current: list[dict[int, int]] = []
    sizes: list[int] = []

    def pack(t: torch.Tensor):
        if current and _storage_key(t) not in param_ptrs:
            current[-1].setdefault(_storage_key(t), t.untyped_storage().nbytes())
        return t

    def record(module, *args):
        current.append({})
        out = module(*args)
        sizes.append(sum(current.pop().values()))
        return out

    unet.enable_gradient_checkpointing(record)
    try:
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            out = forward()
        del out
    finally:
        unet.disable_gradient_checkpointing()
    return sizes


def unet_forward(unet, precision: str, micro: int, latent: int) -> Callable[[], Any]:
    """A U-Net training forward on random inputs, as a CUDA step in `precision` runs it: bf16/fp16
    under autocast with the norms in fp32 (CudaNormPolicy), "no" in fp32. Made inside a
    FakeTensorMode, it computes nothing and still saves what a real step saves."""
    x = torch.randn(micro, 4, latent, latent)
    t = torch.randint(0, 1000, (micro,))
    text = torch.randn(micro, 77, unet.config.cross_attention_dim)

    def forward():
        if precision == "no":
            return unet(x, t, text).sample
        with torch.autocast("cpu", dtype=torch.bfloat16), CudaNormPolicy():
            return unet(x, t, text).sample

    return forward


def unet_saved_bytes(unet, precision: str, micro: int, latent: int, checkpointing: bool) -> SavedBytes:
    """saved_activation_bytes of one unet_forward, with or without gradient checkpointing."""
    if checkpointing:
        unet.enable_gradient_checkpointing()
    try:
        return saved_activation_bytes(unet_forward(unet, precision, micro, latent), list(unet.parameters()))
    finally:
        unet.disable_gradient_checkpointing()
