"""`scr-ft train`, `scr-ft cache-latents`, `scr-ft tiny-model`.

Every `train` flag is generated from a `TrainConfig` field (`TypedConfig.add_arguments`), so the
CLI, YAML files (`--config`), `KEY=VALUE` overrides and run.json speak the same names. Precedence:
TrainConfig defaults < `--config` file < `KEY=VALUE` overrides < flags. `--probe-every N` hands
the trainer the probe's offline proxy as a checkpoint hook (`train_hooks`): the one place where
training and the probe meet.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

from ..errors import reported
from ..train.config import TrainConfig

log = logging.getLogger("scr_ft.probe")


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    """One flag per TrainConfig field: --max-steps, --batch-size, ... (defaults shown in --help)."""
    from ..config.parse import add_overrides_arg

    p.add_argument("--config", help="YAML (or JSON) file of TrainConfig fields; overrides and flags given "
                                    "here take precedence over it")
    p.add_argument("--from-config", help=argparse.SUPPRESS)  # resolved JSON passed to spawned ranks
    add_overrides_arg(p, "run config", "max_steps=100 learning_rate=5e-5")
    TrainConfig.add_arguments(p)


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """`--from-config` (the launcher's resolved JSON, for its ranks) as it is; else `--config`, then
    overrides, then flags. Both read through `TrainConfig.load`."""
    if getattr(args, "from_config", None):
        return TrainConfig.load(args.from_config)
    cfg = TrainConfig.load(getattr(args, "config", None), getattr(args, "overrides", None))
    return dataclasses.replace(cfg, **TrainConfig.given(args))


class ProbeProxy:
    """The trainer's checkpoint hook (train/hooks.py) for `--probe-every N`: the offline proxy on
    every N-th checkpoint. Reads the TrainConfig when called: the trainer resolves its paths."""

    def __init__(self, cfg) -> None:
        self.cfg = cfg

    def prepare(self) -> None:
        from ..probe import ensure_proxy_demos
        from ..probe.envs.demos import read_summary

        if read_summary(self.cfg.probe_demos, missing_ok=True) is None:
            ensure_proxy_demos(self.cfg.probe_demos)

    def __call__(self, step: int, unet_dir: Path) -> dict[str, float]:
        from ..probe import offline_action_error

        if step % self.cfg.probe_every:
            return {}
        # encoded at the run's own resolution (resolved by the trainer), not the preset's 256
        side = {"resolution": self.cfg.resolution} if self.cfg.resolution else None
        m = offline_action_error(self.cfg.pretrained, self.cfg.probe_demos, unet=unet_dir, episodes=5, held_out=1,
                                 epochs=50, seed=self.cfg.seed, encoder_overrides=side)
        log.info("step %d: probe proxy held-out action MSE %.4f (%s, %.0f s)", step, m["action_mse"],
                 m["camera"], m["seconds"])
        return {"probe_action_mse": m["action_mse"], **{f"probe_action_mse/{t}": v for t, v in m["per_task"].items()}}


def train_hooks(cfg) -> list[ProbeProxy]:
    """The checkpoint hooks a TrainConfig asks for: the proxy when `probe_every` is set."""
    return [ProbeProxy(cfg)] if cfg.probe_every else []


def _setup_console_logging() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def cmd_train(args: argparse.Namespace) -> int:
    """Exit codes (through `errors.run_command`): 0, 2 bad input, 3 the loss diverged."""
    from ..train.launch import run_train

    _setup_console_logging()
    cfg = config_from_args(args)
    return run_train(cfg, train_hooks(cfg))


def cmd_cache_latents(args: argparse.Namespace) -> int:
    from ..train.cache import cache_latents

    _setup_console_logging()
    print(cache_latents(args.data, args.pretrained, args.resolution, args.cache_dir, args.batch, args.cpu,
                        args.allow_resize))
    return 0


def cmd_tiny_model(args: argparse.Namespace) -> int:
    from ..models import build_tiny_pipeline

    build_tiny_pipeline(args.out, seed=args.seed, width=args.width, full_size=args.full_size)
    print(args.out)
    return 0


def register(subparsers) -> None:
    """Add `train`, `cache-latents` and `tiny-model` to the `scr-ft` subcommand parser."""
    defaults = TrainConfig()
    p = subparsers.add_parser(
        "train", help="fine-tune the SD-1.5 U-Net on a manifest (paper defaults)",
        description="Fine-tune only the U-Net of a Stable Diffusion pipeline with its denoising loss. "
        "Defaults are the SCR-FT paper's: 5000 steps, global batch 512, lr 1e-4, 256 px, AdamW.",
    )
    add_train_arguments(p)
    p.set_defaults(func=reported(cmd_train))

    c = subparsers.add_parser("cache-latents", help="encode a manifest once with the frozen VAE and text encoder")
    c.add_argument("--data", required=True, help="manifest folder")
    c.add_argument("--pretrained", default=defaults.pretrained, help="hub id or local diffusers folder")
    c.add_argument("--resolution", type=int, help="image side in pixels (default: the manifest's image_size)")
    c.add_argument("--allow-resize", action="store_true", help="accept a --resolution other than the manifest's")
    c.add_argument("--cache-dir", default=None, help="output folder (default: <data>/latent_cache/<fingerprint>)")
    c.add_argument("--batch", type=int, default=32, help="images per VAE forward")
    c.add_argument("--cpu", action="store_true", help="encode on CPU even if a GPU is visible")
    c.set_defaults(func=reported(cmd_cache_latents))

    t = subparsers.add_parser("tiny-model", help="write a tiny random pipeline with SD-1.5's block structure",
                              description="A tiny random SD-like pipeline built as an instrument: a near-deterministic "
                                          "VAE posterior, scaling_factor = 1/std of its latents on procedural frames, "
                                          "and at 128 px every preset layer keeps a >= 2x2 map (docs/miniature.md).")
    t.add_argument("out", help="output folder (diffusers layout)")
    t.add_argument("--seed", type=int, default=0, help="initialisation seed")
    t.add_argument("--width", type=int, default=32, help="first U-Net level's channels (SD-1.5: 320)")
    t.add_argument("--full-size", action="store_true",
                   help="SD-1.5's real sizes instead (random weights, ~4.3 GB): for benchmarks only")
    t.set_defaults(func=reported(cmd_tiny_model))
