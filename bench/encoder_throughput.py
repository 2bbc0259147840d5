"""SCREncoder throughput: images/s with early exit (the paper's layers: down_1..3 + mid) vs a full
U-Net forward, on the same preprocessed images, VAE and prompt.

    python bench/encoder_throughput.py                     # CPU, tiny random pipeline, batch 1/8
    python bench/encoder_throughput.py --full-size --batch 1   # CPU, SD-1.5 sizes (random init; slow)
    python bench/encoder_throughput.py --gpu                # CUDA, SD-1.5 sizes, fp16, batch 1/32/128

Both paths time the whole encoder call (preprocess + VAE + U-Net + resize/concat); "full" only
turns early exit off, so the ratio is what stopping after the mid block saves. Random-init weights
(the SD-1.5 configs from the repo, no download): speed does not depend on the weight values.
The two paths alternate call by call; the speed-up is the median of per-pair ratios, with its
range. Prints one JSON line per setting and a table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def make_encoder(full_size: bool, device: str, dtype: torch.dtype):
    from diffusers import DDPMScheduler

    from scr_ft.encoder import EncoderConfig, SCREncoder
    from scr_ft.models import build_tiny_pipeline

    pipe = build_tiny_pipeline(None, seed=0, full_size=full_size)  # in memory, nothing written
    enc = SCREncoder(pipe.unet, pipe.vae, pipe.text_encoder, pipe.tokenizer,
                     DDPMScheduler.from_config(pipe.scheduler.config), EncoderConfig())
    return enc.to(device=device, dtype=dtype)


def time_interleaved(fns, images, iters: int, warmup: int, cuda: bool) -> list[list[float]]:
    """Seconds per call of each fn, the calls alternating (a shared machine's load hits both alike)."""
    times = [[] for _ in fns]
    for i in range(warmup + iters):
        for fn, out in zip(fns, times):
            if cuda:
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            fn(images)
            if cuda:
                torch.cuda.synchronize()
            if i >= warmup:
                out.append(time.perf_counter() - t0)
    return times


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gpu", action="store_true", help="CUDA, SD-1.5 sizes, fp16 (implies --full-size)")
    ap.add_argument("--full-size", action="store_true", help="SD-1.5 U-Net/VAE/CLIP sizes instead of the tiny model")
    ap.add_argument("--batch", type=int, action="append", help="batch sizes (repeatable)")
    ap.add_argument("--iters", type=int, default=None, help="timed calls per setting")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    cuda = args.gpu
    if cuda and not torch.cuda.is_available():
        print("--gpu: no CUDA device", file=sys.stderr)
        return 2
    full = args.full_size or cuda
    device, dtype = ("cuda", torch.float16) if cuda else ("cpu", torch.float32)
    batches = args.batch or ([1, 32, 128] if cuda else [1, 8])
    iters = args.iters or (20 if cuda else (2 if full else 5))
    enc = make_encoder(full, device, dtype)
    rows = []
    with torch.no_grad():
        for b in batches:
            images = torch.randint(0, 256, (b, 256, 256, 3), dtype=torch.uint8)
            text = enc._text(None, b)

            def full_forward(x, text=text):
                z = enc.latents(x)
                return enc._concat(enc._run_unet(z, text, enc.config.ordered_layers(), early_exit=False))

            early_s, whole_s = time_interleaved([enc, full_forward], images, iters, args.warmup, cuda)
            early, whole = statistics.median(early_s), statistics.median(whole_s)
            ratios = [w / e for e, w in zip(early_s, whole_s)]
            row = {"device": torch.cuda.get_device_name() if cuda else f"cpu x{torch.get_num_threads()}",
                   "model": "sd15" if full else "tiny", "dtype": str(dtype).split(".")[-1], "batch": b,
                   "early_exit_img_s": round(b / early, 2), "full_unet_img_s": round(b / whole, 2),
                   "speedup": round(statistics.median(ratios), 2),
                   "speedup_min": round(min(ratios), 2), "speedup_max": round(max(ratios), 2)}
            if cuda:
                row["peak_mem_gib"] = round(torch.cuda.max_memory_allocated() / 2**30, 2)
            print(json.dumps(row), flush=True)
            rows.append(row)
    print("\n| device | model | dtype | batch | early exit img/s | full U-Net img/s | speed-up (min-max) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['device']} | {r['model']} | {r['dtype']} | {r['batch']} | {r['early_exit_img_s']} | "
              f"{r['full_unet_img_s']} | {r['speedup']}x ({r['speedup_min']}-{r['speedup_max']}) |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
