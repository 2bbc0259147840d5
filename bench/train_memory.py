"""Memory of one SD-1.5 U-Net training step, measured on CPU, and the micro-batch each card fits.

    python bench/train_memory.py                    # full size on fake tensors: exact bytes, no arithmetic
    python bench/train_memory.py --tiny --real      # the tiny test U-Net on real tensors
    flock /work/wt/bigmem.lock python bench/train_memory.py --real --precisions no   # full size, real: ~7 GB

What it measures (random init, SD-1.5's unet/config.json, SDPA attention, 256 px = 32x32 latents):
  parameters        counted; gradients are the same size, AdamW's two moments twice that (fp32)
  activations       bytes autograd saves for backward in one forward (saved-tensor hooks, distinct
                    storages, parameters excluded) at micro-batch 1 and 2: the slope is per image,
                    the intercept is what does not grow with the batch (autocast's weight copies)
  checkpointing     the same with diffusers' gradient checkpointing on, plus the largest checkpointed
                    block's saved bytes (recomputed in backward, one block at a time)
in fp32 and under bf16 autocast (what `--mixed-precision bf16` runs), with group_norm and layer_norm
moved to fp32 as CUDA's autocast runs them (CPU's runs them in bf16; the other lists are close but
not identical, one reason this is a model until a GPU measures it). Then the
table docs/training.md carries: the largest micro-batch scr_ft/train/memory.py's model allows on
24 / 40 / 48 / 80 GB cards, with and without checkpointing.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time
from contextlib import nullcontext
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "2")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch
from torch._subclasses.fake_tensor import FakeTensorMode

from scr_ft.train.memory import (
    GIB,
    MARGIN_BYTES,
    MARGIN_FRACTION,
    checkpointed_block_bytes,
    memory_model,
    unet_forward,
    unet_saved_bytes,
)

CARDS_GB = (24, 40, 48, 80)


def build_unet(tiny: bool):
    from diffusers import UNet2DConditionModel

    from scr_ft.models import sd15_unet_config

    config = sd15_unet_config()
    if tiny:  # the tiny pipeline's U-Net shape, enough to exercise every path
        config.update(block_out_channels=[32, 64], down_block_types=["CrossAttnDownBlock2D", "DownBlock2D"],
                      up_block_types=["UpBlock2D", "CrossAttnUpBlock2D"], layers_per_block=1,
                      cross_attention_dim=32, attention_head_dim=4)
    torch.manual_seed(0)
    return UNet2DConditionModel.from_config(config).train()


def rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tiny", action="store_true", help="the tiny test U-Net instead of SD-1.5's")
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--precisions", default="bf16,no", help="comma list of bf16 and no (fp32)")
    parser.add_argument("--real", action="store_true",
                        help="real tensors (slow on CPU: bf16 is emulated without AVX-512) instead of fake ones")
    args = parser.parse_args()
    # FakeTensorMode: shapes and dtypes only, every op's real dispatch (autocast included), no arithmetic;
    # tests/train/test_memory.py checks that it saves what real tensors save
    mode = nullcontext() if args.real else FakeTensorMode()
    with mode:
        run(args)


def run(args) -> None:
    latent = args.resolution // 8
    print(f"load before: {subprocess.run(['uptime'], capture_output=True, text=True, check=False).stdout.strip()}")
    t0 = time.perf_counter()
    unet = build_unet(args.tiny)
    params = sum(p.numel() for p in unet.parameters())
    print(f"U-Net: {'tiny' if args.tiny else 'SD-1.5'} ({'real' if args.real else 'fake'} tensors) {params:,} parameters; fp32 weights {4 * params / GIB:.2f} GiB, "
          f"gradients {4 * params / GIB:.2f} GiB, AdamW moments {8 * params / GIB:.2f} GiB "
          f"(static {16 * params / GIB:.2f} GiB; EMA adds {4 * params / GIB:.2f})")
    figures: dict[str, dict[str, tuple[int, int]]] = {}
    for precision in args.precisions.split(","):
        got = figures[precision] = {}
        for name in ("plain", "checkpointing", "block"):
            if name == "block":  # per block: (slope, intercept); the model takes the largest of each
                b1, b2 = (checkpointed_block_bytes(unet, unet_forward(unet, precision, m, latent)) for m in (1, 2))
                slope, fixed = max(y - x for x, y in zip(b1, b2)), max(2 * x - y for x, y in zip(b1, b2))
                s1, s2, by_dtype = slope + fixed, 2 * slope + fixed, {}
                print(f"     {len(b1)} checkpointed blocks, largest at micro 1: {max(b1) / 2**20:.1f} MiB")
            else:
                s1 = unet_saved_bytes(unet, precision, 1, latent, name == "checkpointing").total
                saved2 = unet_saved_bytes(unet, precision, 2, latent, name == "checkpointing")
                s2, by_dtype = saved2.total, saved2.by_dtype or {}
            got[name] = (s2 - s1, 2 * s1 - s2)
            dtypes = f"  (micro 2 by dtype: {', '.join(f'{k} {v / GIB:.3f}' for k, v in sorted(by_dtype.items()))} GiB)"
            print(f"{precision:4s} {name:13s}: saved {s1 / GIB:.3f} / {s2 / GIB:.3f} GiB at micro 1 / 2 -> "
                  f"{(s2 - s1) / 2**20:.1f} MiB per image + {(2 * s1 - s2) / GIB:.3f} GiB fixed"
                  f"{dtypes if by_dtype else ''}  [{time.perf_counter() - t0:.0f} s, peak RSS {rss_gb():.1f} GB]")
    print("\nSD15_ACTIVATIONS_256 = {  # for scr_ft/train/memory.py")
    for precision, got in figures.items():
        print(f'    "{precision}": {{' + ", ".join(f'"{k}": {v}' for k, v in got.items()) + "},")
    print("}")
    print(f"\nlargest micro-batch the model allows (margin {MARGIN_FRACTION:.0%} + {MARGIN_BYTES / GIB:.1f} GiB; "
          f"card = its nominal GB as free bytes, 10^9; mixed precision bf16 / fp32 ('no'), plain / checkpointing):")
    print("| card | " + " | ".join(f"{p} {'ckpt' if c else 'plain'}" for p in figures for c in (False, True)) + " |")
    print("|---|" + "---:|" * (2 * len(figures)))
    for gb in CARDS_GB:
        cells = [str(memory_model(figures[p], c, params).largest_micro(gb * 10**9)) for p in figures
                 for c in (False, True)]
        print(f"| {gb} GB | " + " | ".join(cells) + " |")
    for p, figure in figures.items():
        for c in (False, True):
            m = memory_model(figure, c, params)
            print(f"{p} {'ckpt ' if c else 'plain'}: estimate {m.static_bytes / GIB:.2f} GiB static + "
                  f"{m.fixed_bytes / GIB:.2f} GiB fixed + {m.activations_per_image / 2**20:.1f} MiB x micro")
    print(f"peak RSS {rss_gb():.1f} GB, {time.perf_counter() - t0:.0f} s; "
          f"load after: {subprocess.run(['uptime'], capture_output=True, text=True, check=False).stdout.strip()}")


if __name__ == "__main__":
    main()
