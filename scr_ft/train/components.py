"""Load the pipeline parts with diffusers/transformers `from_pretrained` (hub id or local folder)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

REQUIRED_SUBFOLDERS = ("unet", "vae", "text_encoder", "tokenizer", "scheduler")


def check_pretrained(pretrained: str) -> None:
    """A local path must be a complete diffusers folder; anything else is treated as a hub id.

    Raises:
        FileNotFoundError: a local folder lacks model_index.json or a needed subfolder.
    """
    path = Path(pretrained)
    if not path.exists():
        if pretrained.startswith((".", "/", "~")) or pretrained.count("/") > 1:
            raise FileNotFoundError(f"--pretrained {pretrained}: no such folder (and not a hub id)")
        return
    missing = [p for p in ("model_index.json", *REQUIRED_SUBFOLDERS) if not (path / p).exists()]
    if missing:
        raise FileNotFoundError(
            f"--pretrained {pretrained}: not a complete diffusers folder, missing {', '.join(missing)} "
            "(`scr-ft tiny-model OUT` writes a small one for tests)"
        )


@dataclass
class Frozen:
    """The parts that never train: VAE, CLIP text encoder, tokenizer."""

    vae: Any
    text_encoder: Any
    tokenizer: Any

    def cast(self, dtype: torch.dtype) -> Frozen:
        self.vae.to(dtype=dtype)
        self.text_encoder.to(dtype=dtype)
        return self


def load_tokenizer(pretrained: str):
    from transformers import CLIPTokenizer

    return CLIPTokenizer.from_pretrained(pretrained, subfolder="tokenizer")


def load_frozen(pretrained: str, device: torch.device) -> Frozen:
    """VAE and text encoder in fp32, eval mode, requires_grad off (`.cast()` them for inference)."""
    from diffusers import AutoencoderKL
    from transformers import CLIPTextModel

    vae = AutoencoderKL.from_pretrained(pretrained, subfolder="vae")
    text_encoder = CLIPTextModel.from_pretrained(pretrained, subfolder="text_encoder")
    for m in (vae, text_encoder):
        m.requires_grad_(False)
        m.eval()
        m.to(device)
    return Frozen(vae=vae, text_encoder=text_encoder, tokenizer=load_tokenizer(pretrained))


def load_unet(pretrained: str, attention: str):
    from diffusers import UNet2DConditionModel

    unet = UNet2DConditionModel.from_pretrained(pretrained, subfolder="unet")
    if attention == "eager":
        from diffusers.models.attention_processor import AttnProcessor

        unet.set_attn_processor(AttnProcessor())
    # "sdpa" is diffusers' default processor (AttnProcessor2_0) on torch >= 2.0.
    return unet


def load_noise_scheduler(pretrained: str):
    """The model's own DDPM training schedule (betas, timesteps, prediction_type)."""
    from diffusers import DDPMScheduler

    return DDPMScheduler.from_pretrained(pretrained, subfolder="scheduler")


def frozen_fingerprint(frozen: Frozen, resolution: int) -> str:
    """Identify what a latent cache depends on: VAE + text encoder weights and configs, resolution."""
    h = hashlib.sha256()
    h.update(json.dumps({"resolution": resolution, "vae": dict(frozen.vae.config)}, sort_keys=True,
                        default=str).encode())
    h.update(frozen.text_encoder.config.to_json_string().encode())
    for model in (frozen.vae, frozen.text_encoder):
        for name, t in sorted(model.state_dict().items()):
            h.update(name.encode())
            h.update(t.detach().float().cpu().numpy().tobytes())
    return h.hexdigest()[:16]
