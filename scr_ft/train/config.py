"""The fine-tuning run config: one typed dataclass, checked before any GPU time is spent.

Defaults are the paper's SCR-FT settings (5,000 steps, global batch 512, lr 1e-4, 256 px, AdamW,
only the U-Net trains). Every field's `help` doubles as `scr-ft train --help` text, and a YAML file
given with `--config` may set any field by name (an unknown key is an error).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from ..config.parse import config_field as _f
from ..config.typed import TypedConfig
from ..errors import ConfigError

PAPER_BASE_MODEL = "stable-diffusion-v1-5/stable-diffusion-v1-5"
LR_SCHEDULES = ("constant", "linear", "cosine")
PRECISIONS = ("no", "bf16", "fp16")
ATTENTION = ("sdpa", "eager")
TRACKERS = ("tensorboard", "wandb", "tensorboard,wandb", "none")


@dataclass
class TrainConfig(TypedConfig):
    config_name: ClassVar[str] = "train config"

    # --- what to train on and where to write -------------------------------------------------
    data: str = _f("", "manifest folder written by `scr-ft build-dataset` (columns image, caption)")
    output_dir: str = _f("", "run folder: run.json, metrics.jsonl, checkpoint-<step>/, loss.png")
    pretrained: str = _f(PAPER_BASE_MODEL, "hub id or local diffusers folder (model_index.json, unet/, vae/, ...)")
    # --- processes -------------------------------------------------------------------------
    gpus: int | None = _f(None, "processes per node, one per GPU (default: every visible GPU, or 1 with --cpu)")
    nodes: int = _f(1, "number of nodes; the run checks world size == gpus x nodes at start-up")
    cpu: bool = _f(False, "run on CPU; with --gpus N it starts N real DDP processes on gloo (tests, demos)")
    # --- the paper's optimisation settings --------------------------------------------------
    max_steps: int = _f(5000, "optimizer steps (paper: 5000)")
    batch_size: int = _f(512, "GLOBAL batch per optimizer step, over all processes (paper: 512)")
    micro_batch_size: int | None = _f(
        None, "images per process per forward; default: the largest divisor of the per-process batch that the "
              "memory model fits in the GPU's free memory (docs/training.md), or 8 on CPU; halved on an "
              "out-of-memory error in the first steps"
    )
    learning_rate: float = _f(1e-4, "AdamW learning rate (paper: 1e-4)")
    adam_beta1: float = _f(0.9, "AdamW beta1")
    adam_beta2: float = _f(0.999, "AdamW beta2")
    weight_decay: float = _f(1e-2, "AdamW decoupled weight decay")
    adam_epsilon: float = _f(1e-8, "AdamW epsilon")
    lr_scheduler: str = _f("constant", "learning-rate schedule after warmup", choices=LR_SCHEDULES)
    lr_warmup_steps: int = _f(0, "linear warmup steps (0: none)")
    max_grad_norm: float = _f(1.0, "clip the global gradient L2 norm to this (0: no clipping; pre-clip norm is logged)")
    resolution: int | None = _f(None, "training image side in pixels; images are resized+centre-cropped (default: "
                                      "the manifest's image_size, 256 when it records none; paper: 256)")
    allow_resize: bool = _f(False, "train at a --resolution other than the manifest's image_size (its images are "
                                   "then resized on every read); without it the mismatch is refused")
    seed: int = _f(0, "seed for data order, noise and timesteps; each rank derives its own stream")
    # --- speed -----------------------------------------------------------------------------
    mixed_precision: str | None = _f(
        None, "unset: the launcher's, else bf16 on CUDA with bf16 support, else no", choices=PRECISIONS
    )
    gradient_checkpointing: bool = _f(False, "recompute U-Net activations in backward: less memory, ~1/3 more compute")
    attention: str = _f("sdpa", "attention kernel: torch scaled_dot_product_attention or eager", choices=ATTENTION)
    cache_latents: bool = _f(True, "encode the manifest once with the frozen VAE and text encoder, then train on the "
                                   "cache (--no-cache-latents: run them on every step)")
    cache_dir: str | None = _f(None, "latent cache folder (default: <data>/latent_cache/<fingerprint>)")
    num_workers: int = _f(4, "data-loader worker processes per rank (0: load in the training process)")
    shuffle_buffer: int = _f(4096, "rows in each rank's seeded shuffle buffer")
    skip_duplicates: bool = _f(True, "leave out rows the manifest marks `duplicate_of` (recipe filters: "
                                     "near_duplicates); --no-skip-duplicates trains on them too")
    # --- optional objective variants, all off by default ----------------------------------------
    ema: bool = _f(False, "keep an EMA of the U-Net weights, saved as unet_ema/ beside unet/")
    ema_decay: float = _f(0.9999, "EMA decay per optimizer step")
    snr_gamma: float | None = _f(None, "min-SNR loss weighting with this gamma (Hang et al. 2023; 5.0 is usual)")
    noise_offset: float = _f(0.0, "add this x per-channel N(0,1) offset to the noise (0: off)")
    proportion_empty_prompts: float = _f(0.0, "caption dropout: this fraction of training rows get the empty "
                                              "prompt, the one the encoder extracts with (paper: 0)")
    # --- does it learn the images? ---------------------------------------------------------------
    validation_rows: int = _f(0, "hold this many manifest rows out of training (a fixed split, the same for every "
                                 "seed) and log their denoising loss at fixed noise and timesteps as heldout_loss, "
                                 "beside content_free_floor, the loss of a denoiser that ignores the image (0: off)")
    validation_every: int | None = _f(None, "steps between held-out losses (also at step 0 and the last step); "
                                            "default: checkpoint_every")
    # --- checkpoints and logging ---------------------------------------------------------------
    checkpoint_every: int = _f(500, "save RUN/checkpoint-<step>/ every this many steps (and at the end)")
    checkpoints_total_limit: int | None = _f(3, "keep only the newest this many checkpoints (none: keep all)")
    resume: str | None = _f(None, "latest (newest intact checkpoint in output_dir), a step N (output_dir/"
                                  "checkpoint-N) or a checkpoint folder path; its sha256s are checked first")
    log_every: int = _f(10, "write a metrics.jsonl line (and TensorBoard scalars) every this many steps")
    report_to: str = _f("tensorboard", "tensorboard (RUN/tensorboard), wandb (RUN/wandb; WANDB_MODE=offline works "
                                       "with no network), both (tensorboard,wandb) or none; through accelerate",
                        choices=TRACKERS)
    # --- encoder probe proxy (needs the probe extra) ------------------------------------------
    probe_every: int | None = _f(None, "every N steps (a multiple of checkpoint_every): held-out action MSE of "
                                       "BC on the checkpoint's frozen features over Franka-Kitchen demos, logged as "
                                       "probe_action_mse (none: off)")
    probe_demos: str = _f("demos/fk-proxy", "demos the --probe-every proxy reads; written once (5 per task, "
                                            "left camera, 128 px) when missing")

    # ------------------------------------------------------------------------------------------
    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def from_yaml(cls, path: str | Path, overrides: list[str] | None = None) -> TrainConfig:
        """`TypedConfig.load`, the one loader (`--config` and `--from-config` read through it too)."""
        return cls.load(path, overrides)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def problems(self) -> list[str]:
        p: list[str] = []
        if not self.data:
            p.append("data: required (a manifest folder from `scr-ft build-dataset`)")
        if not self.output_dir:
            p.append("output_dir: required (the run folder)")
        positive = {
            "max_steps": self.max_steps, "batch_size": self.batch_size,
            "checkpoint_every": self.checkpoint_every, "log_every": self.log_every, "nodes": self.nodes,
            "shuffle_buffer": self.shuffle_buffer,
        }
        for key, value in positive.items():
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                p.append(f"{key}: must be a positive integer, got {value!r}")
        for key in ("gpus", "micro_batch_size", "checkpoints_total_limit"):
            v = getattr(self, key)
            if v is not None and (not isinstance(v, int) or v < 1):
                p.append(f"{key}: must be a positive integer or unset, got {v!r}")
        if self.probe_every is not None:
            if not isinstance(self.probe_every, int) or self.probe_every < 1:
                p.append(f"probe_every: must be a positive integer or unset, got {self.probe_every!r}")
            elif isinstance(self.checkpoint_every, int) and self.checkpoint_every > 0 \
                    and self.probe_every % self.checkpoint_every:
                p.append(f"probe_every: {self.probe_every} must be a multiple of checkpoint_every "
                         f"({self.checkpoint_every}): the proxy reads the saved checkpoint")
        if self.resolution is not None and (not isinstance(self.resolution, int) or isinstance(self.resolution, bool)
                                            or self.resolution < 1):
            p.append(f"resolution: must be a positive integer or unset, got {self.resolution!r}")
        elif isinstance(self.resolution, int) and self.resolution % 8:
            p.append(f"resolution: must be a multiple of 8 (the VAE downsamples x8), got {self.resolution}")
        if not self.learning_rate > 0:
            p.append(f"learning_rate: must be > 0, got {self.learning_rate!r}")
        if self.max_grad_norm < 0:
            p.append(f"max_grad_norm: must be >= 0 (0 disables clipping), got {self.max_grad_norm!r}")
        if self.lr_warmup_steps < 0:
            p.append(f"lr_warmup_steps: must be >= 0, got {self.lr_warmup_steps!r}")
        if self.num_workers < 0:
            p.append(f"num_workers: must be >= 0, got {self.num_workers!r}")
        if not 0.0 < self.ema_decay < 1.0:
            p.append(f"ema_decay: must be in (0, 1), got {self.ema_decay!r}")
        if self.snr_gamma is not None and not self.snr_gamma > 0:
            p.append(f"snr_gamma: must be > 0 or unset, got {self.snr_gamma!r}")
        if not isinstance(self.validation_rows, int) or isinstance(self.validation_rows, bool) \
                or self.validation_rows < 0:
            p.append(f"validation_rows: must be an integer >= 0, got {self.validation_rows!r}")
        if self.validation_every is not None and (not isinstance(self.validation_every, int)
                                                  or self.validation_every < 1):
            p.append(f"validation_every: must be a positive integer or unset, got {self.validation_every!r}")
        if not 0.0 <= self.proportion_empty_prompts <= 1.0:
            p.append(f"proportion_empty_prompts: must be in [0, 1], got {self.proportion_empty_prompts!r}")
        if self.noise_offset < 0:
            p.append(f"noise_offset: must be >= 0, got {self.noise_offset!r}")
        for key, allowed in (("lr_scheduler", LR_SCHEDULES), ("attention", ATTENTION), ("report_to", TRACKERS)):
            if getattr(self, key) not in allowed:
                p.append(f"{key}: {getattr(self, key)!r} is not one of {', '.join(allowed)}")
        if self.mixed_precision is not None and self.mixed_precision not in PRECISIONS:
            p.append(f"mixed_precision: {self.mixed_precision!r} is not one of {', '.join(PRECISIONS)}")
        if self.cpu and self.mixed_precision == "fp16":
            p.append("mixed_precision: fp16 needs CUDA; use bf16 or no with --cpu")
        if self.cache_dir and not self.cache_latents:
            p.append("cache_dir: set but cache_latents is off; drop --no-cache-latents to train on that cache")
        return p

    def trackers(self) -> list[str]:
        """accelerate's `log_with` names for report_to (empty: none)."""
        return [] if self.report_to == "none" else self.report_to.split(",")

    def world_size(self) -> int:
        return (self.gpus or 1) * self.nodes


def resolve_pretrained(pretrained: str) -> str:
    """A local model folder as an absolute path (a hub id is kept as it is)."""
    path = Path(pretrained).expanduser()
    return str(path.resolve()) if path.is_dir() else pretrained


@dataclass(frozen=True)
class BatchPlan:
    """How the global batch splits: global = world_size x micro_batch x grad_accum.

    `reason` says who chose the micro-batch: "user" (micro_batch_size), "model" (the largest
    divisor the memory model fits on the card, train/memory.py), "cpu cap", or "back-off" (halved
    after a CUDA out-of-memory error in the first steps).
    """

    world_size: int
    micro_batch: int
    grad_accum: int
    reason: str = "user"

    @property
    def global_batch(self) -> int:
        return self.world_size * self.micro_batch * self.grad_accum

    def halved(self) -> BatchPlan:
        """The largest divisor of the micro-batch up to its half (its half when even), the accumulation
        raised to match: the same global batch, and each old micro-batch splits into whole new ones."""
        m = self.micro_batch
        if m < 2:
            raise ValueError("micro-batch 1 cannot be smaller")
        new = max(d for d in range(1, m // 2 + 1) if m % d == 0)
        return BatchPlan(self.world_size, new, self.grad_accum * (m // new), "back-off")


CPU_MICRO_CAP = 8  # keeps a CPU step short


def plan_batch(cfg: TrainConfig, world_size: int, on_gpu: bool, fits: int | None = None) -> BatchPlan:
    """Derive per-process micro-batch and gradient accumulation from the global batch.

    Without micro_batch_size the micro-batch is the largest divisor of the per-process batch up to
    `fits` (on GPU: what the memory model says the card holds; unset: no limit, for a check before
    the model is loaded) or CPU_MICRO_CAP on CPU.

    Raises:
        ConfigError: the global batch does not split evenly, or nothing fits the card.
    """
    if cfg.batch_size % world_size:
        raise ConfigError("train config", [
            f"batch_size: the global batch {cfg.batch_size} must divide evenly over {world_size} processes"
        ])
    per_rank = cfg.batch_size // world_size
    if cfg.micro_batch_size is not None:
        micro, reason = cfg.micro_batch_size, "user"
        if per_rank % micro:
            msg = (f"micro_batch_size: {micro} must divide the per-process batch {per_rank} "
                   f"(batch_size {cfg.batch_size} / {world_size} processes)")
            raise ConfigError("train config", [msg])
    else:
        if on_gpu and fits is not None and fits < 1:
            raise ConfigError("train config", [
                ("micro_batch_size: the memory model fits no image on this GPU beside the weights, gradients "
                 "and AdamW state (docs/training.md, 'Memory'); free the card or set micro_batch_size to try anyway")])
        cap, reason = (per_rank if fits is None else fits, "model") if on_gpu else (CPU_MICRO_CAP, "cpu cap")
        micro = max(d for d in range(1, min(cap, per_rank) + 1) if per_rank % d == 0)
    return BatchPlan(world_size=world_size, micro_batch=micro, grad_accum=per_rank // micro, reason=reason)
