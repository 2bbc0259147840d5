"""Exponential moving average of the U-Net weights (fp32 shadow), exported as `unet_ema/`."""

from __future__ import annotations

from pathlib import Path

import torch


class EMA:
    """shadow <- decay * shadow + (1 - decay) * weights, after every optimizer step.

    Not diffusers' `EMAModel`, for two reasons: its decay is min(decay, (1 + n) / (10 + n)) at step n
    unless told otherwise (a warmup the `ema_decay` option does not promise), and its
    `save_pretrained` writes its own state (decay, optimization_step, ...) into the U-Net's
    config.json, while `unet_ema/` here is a plain diffusers U-Net folder that export ships as is
    and resume reads back bit-exactly (fp32 shadow, safetensors). With `min_decay=decay,
    update_after_step=-1` EMAModel computes the same average (tests/train/test_diffusers_parity.py).
    """

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.shadow = {n: p.detach().float().clone() for n, p in model.named_parameters() if p.requires_grad}

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        for n, p in model.named_parameters():
            if n in self.shadow:
                self.shadow[n].lerp_(p.detach().float(), 1.0 - self.decay)

    def save_pretrained(self, model: torch.nn.Module, out_dir: str | Path) -> None:
        """Write a diffusers folder with the model's config and the EMA weights (no extra keys)."""
        ema_model = type(model).from_config(model.config)
        state = {k: v.detach().float().cpu() for k, v in model.state_dict().items()}
        state.update({k: v.cpu() for k, v in self.shadow.items()})
        ema_model.load_state_dict(state, strict=True)
        ema_model.save_pretrained(str(out_dir), safe_serialization=True)

    def load_pretrained(self, ema_dir: str | Path, device: torch.device) -> None:
        from safetensors.torch import load_file

        state = load_file(str(Path(ema_dir) / "diffusion_pytorch_model.safetensors"))
        missing = set(self.shadow) - set(state)
        if missing:
            raise ValueError(f"{ema_dir}: EMA weights missing {len(missing)} parameters, e.g. {sorted(missing)[:3]}")
        for n in self.shadow:
            self.shadow[n] = state[n].to(device, dtype=torch.float32)
