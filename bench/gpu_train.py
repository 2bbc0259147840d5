"""Full-size SD-1.5 U-Net training throughput on one GPU: images/s and MFU per micro-batch.

    python bench/gpu_train.py                          # bf16, 256 px, micro-batch 32/64/128
    python bench/gpu_train.py --micro 64 --gradient-checkpointing --peak-tflops 989

Random-init U-Net from the SD-1.5 config in the repo (no download), random latents (4x32x32) and
text states (77x768) as the latent cache would supply, the recipe's own `denoising_loss`, fused
AdamW, bf16 autocast, SDPA attention. MFU counts 537 GFLOP per image (U-Net forward+backward at
256 px, measured with torch's FlopCounterMode; gradient checkpointing's extra forward is not
counted as useful work). Prints one JSON line per micro-batch and a table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

GFLOP_PER_IMAGE = 537.0  # U-Net fwd+bwd, 32x32 latent


def bench_micro(unet, sched, opt, micro: int, steps: int, warmup: int, dtype) -> dict:
    from scr_ft.train.objective import denoising_loss

    dev = torch.device("cuda")
    latents = torch.randn(micro, 4, 32, 32, device=dev)
    text = torch.randn(micro, 77, 768, device=dev, dtype=dtype)
    gen = torch.Generator(device=dev).manual_seed(0)
    torch.cuda.reset_peak_memory_stats()
    for i in range(warmup + steps):
        if i == warmup:
            torch.cuda.synchronize()
            t0 = time.perf_counter()
        with torch.autocast("cuda", dtype=dtype):
            loss = denoising_loss(unet, sched, latents, text, gen)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(unet.parameters(), 1.0)
        opt.step()
        opt.zero_grad(set_to_none=True)
    torch.cuda.synchronize()
    dt = time.perf_counter() - t0
    return {"micro_batch": micro, "step_s": dt / steps, "images_per_s": micro * steps / dt,
            "peak_mem_gib": torch.cuda.max_memory_allocated() / 2**30, "loss": float(loss)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--micro", type=int, nargs="+", default=[32, 64, 128])
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--dtype", choices=["bf16", "fp16"], default="bf16")
    p.add_argument("--gradient-checkpointing", action="store_true")
    p.add_argument("--peak-tflops", type=float, default=None,
                   help="dense peak of the card for --dtype (default: 989 for H100/H200, 312 for A100)")
    args = p.parse_args()
    if not torch.cuda.is_available():
        sys.exit("bench/gpu_train.py needs a CUDA GPU")
    from diffusers import DDPMScheduler, UNet2DConditionModel

    from scr_ft.models import sd15_unet_config
    from scr_ft.models.tiny import SD15_SCHEDULER

    name = torch.cuda.get_device_name()
    peak = args.peak_tflops or (989.0 if ("H100" in name or "H200" in name) else 312.0 if "A100" in name else None)
    dtype = torch.bfloat16 if args.dtype == "bf16" else torch.float16
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    torch.manual_seed(0)
    unet = UNet2DConditionModel.from_config(sd15_unet_config()).cuda().train()
    if args.gradient_checkpointing:
        unet.enable_gradient_checkpointing()
    sched = DDPMScheduler(**{k: v for k, v in SD15_SCHEDULER.items() if k not in ("skip_prk_steps", "set_alpha_to_one")})
    opt = torch.optim.AdamW(unet.parameters(), lr=1e-4, fused=True)
    rows = []
    for micro in args.micro:
        try:
            r = bench_micro(unet, sched, opt, micro, args.steps, args.warmup, dtype)
        except torch.cuda.OutOfMemoryError:
            r = {"micro_batch": micro, "error": "out of memory"}
        opt.zero_grad(set_to_none=True)
        torch.cuda.empty_cache()
        if "images_per_s" in r and peak:
            r["mfu"] = r["images_per_s"] * GFLOP_PER_IMAGE / (peak * 1e3)
        r.update(device=name, dtype=args.dtype, gradient_checkpointing=args.gradient_checkpointing)
        print(json.dumps(r), flush=True)
        rows.append(r)
    print(f"\n{name}, {args.dtype}, 256 px, checkpointing={args.gradient_checkpointing}, peak {peak} TFLOP/s")
    print(f"{'micro':>5} {'img/s':>8} {'step s':>7} {'MFU':>6} {'mem GiB':>8}")
    for r in rows:
        if "error" in r:
            print(f"{r['micro_batch']:5d} {r['error']}")
        else:
            mfu = f"{100 * r['mfu']:5.1f}%" if "mfu" in r else "  n/a"
            print(f"{r['micro_batch']:5d} {r['images_per_s']:8.1f} {r['step_s']:7.3f} {mfu:>6} {r['peak_mem_gib']:8.1f}")
    best = max((r for r in rows if "images_per_s" in r), key=lambda r: r["images_per_s"], default=None)
    if best:
        minutes = 5000 * 512 / best["images_per_s"] / 60
        print(f"paper run (5000 x 512 images) at micro-batch {best['micro_batch']}: {minutes:.0f} min on one such GPU")


if __name__ == "__main__":
    main()
