"""Throughput of `scr-ft train` (latent cache) vs a plain loop that runs the VAE and CLIP every step.

    python bench/train_throughput.py                      # tiny model, CPU, ~2 minutes
    python bench/train_throughput.py --resolution 256 --steps 30 --pretrained PATH
    python bench/train_throughput.py --full-size --resolution 256 --batch 1 --rows 16 --steps 6 --warmup 2

The plain loop is what a diffusers-style text-to-image trainer does: decode JPEG, encode it with
the VAE, encode the caption with CLIP, then the U-Net step. Both sides train the same model on the
same manifest with the same batch, loader workers and precision, in this one process; only
the first `--warmup` steps are excluded from timing. Prints steps/s, images/s and the ratio.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def make_manifest(root: Path, rows: int, size: int) -> Path:
    from tests.synthetic import write_synthetic_manifest as write_manifest

    per_shard = 64
    return write_manifest(root, [min(per_shard, rows - i) for i in range(0, rows, per_shard)], image_size=size)


def plain_loop(model: str, data: str, steps: int, batch: int, resolution: int, workers: int, warmup: int) -> None:
    """VAE + CLIP + U-Net every step, like a diffusers-style text-to-image trainer."""
    from diffusers import AutoencoderKL, DDPMScheduler, UNet2DConditionModel
    from transformers import CLIPTextModel, CLIPTokenizer

    from scr_ft.manifest import Manifest
    from scr_ft.train.rows import manifest_pixels

    tok = CLIPTokenizer.from_pretrained(model, subfolder="tokenizer")
    vae = AutoencoderKL.from_pretrained(model, subfolder="vae").requires_grad_(False).eval()
    text_encoder = CLIPTextModel.from_pretrained(model, subfolder="text_encoder").requires_grad_(False).eval()
    unet = UNet2DConditionModel.from_pretrained(model, subfolder="unet").train()
    sched = DDPMScheduler.from_pretrained(model, subfolder="scheduler")
    opt = torch.optim.AdamW(unet.parameters(), lr=1e-4)
    rows = Manifest(data).table(["image", "caption"]).to_pylist()

    class Rows(torch.utils.data.Dataset):
        def __len__(self):
            return len(rows)

        def __getitem__(self, i):
            ids = tok(rows[i]["caption"], padding="max_length", max_length=77, truncation=True,
                      return_tensors="pt").input_ids[0]
            return manifest_pixels(rows[i]["image"], resolution), ids

    loader = torch.utils.data.DataLoader(Rows(), batch_size=batch, shuffle=True, num_workers=workers,
                                         drop_last=True, persistent_workers=workers > 0)
    it, done = iter(loader), 0
    while done < steps:
        try:
            pixels, ids = next(it)
        except StopIteration:
            it = iter(loader)
            continue
        with torch.no_grad():
            latents = vae.encode(pixels).latent_dist.sample() * vae.config.scaling_factor
            text = text_encoder(ids)[0]
        noise = torch.randn_like(latents)
        t = torch.randint(0, sched.config.num_train_timesteps, (latents.shape[0],))
        pred = unet(sched.add_noise(latents, noise, t), t, encoder_hidden_states=text).sample
        loss = torch.nn.functional.mse_loss(pred.float(), noise.float())
        loss.backward()
        torch.nn.utils.clip_grad_norm_(unet.parameters(), 1.0)
        opt.step()
        opt.zero_grad(set_to_none=True)
        done += 1


def scr_ft_run(model: str, data: str, out: Path, steps: int, batch: int, resolution: int, workers: int,
               warmup: int, cache: bool) -> None:
    """`scr-ft train` in this process, single rank, no checkpoints until the end."""
    from scr_ft.train.config import TrainConfig
    from scr_ft.train.launch import run_train

    cfg = TrainConfig(data=data, pretrained=model, output_dir=str(out), cpu=not torch.cuda.is_available(),
                      gpus=1, max_steps=steps, batch_size=batch, micro_batch_size=batch, resolution=resolution,
                      num_workers=workers, checkpoint_every=10**6, log_every=1, report_to="none",
                      cache_latents=cache, mixed_precision="no")
    run_train(cfg)


VARIANTS = {
    "plain": "plain loop (VAE+CLIP every step)",
    "uncached": "scr-ft train --no-cache-latents",
    "cached": "scr-ft train (default: cached latents)",
}


def run_variant(args) -> dict[str, list[float]]:
    """Time one loop by the optimizer's steps: wall seconds and this process's CPU seconds per step.

    CPU seconds are what a shared machine cannot distort; on a dedicated box both agree.
    """
    from torch.optim.optimizer import register_optimizer_step_post_hook

    marks = []
    handle = register_optimizer_step_post_hook(
        lambda *a: marks.append((time.perf_counter(), time.process_time())))
    common = (args.steps, args.batch, args.resolution, args.workers, args.warmup)
    if args.variant == "plain":
        plain_loop(args.pretrained, args.data, *common)
    else:
        out = Path(tempfile.mkdtemp(prefix=f"scr_ft_bench_{args.variant}_"))
        scr_ft_run(args.pretrained, args.data, out, *common, cache=args.variant == "cached")
    handle.remove()
    steps = list(itertools.pairwise(marks))[max(0, args.warmup - 1) :]
    return {"wall": [b[0] - a[0] for a, b in steps], "cpu": [b[1] - a[1] for a, b in steps]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pretrained", help="diffusers folder (default: a fresh `scr-ft tiny-model`)")
    p.add_argument("--full-size", action="store_true",
                   help="benchmark a random pipeline with SD-1.5's real sizes (needs ~16 GB RAM on CPU)")
    p.add_argument("--rows", type=int, default=256)
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--steps", type=int, default=25)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--workers", type=int, default=0, help="loader workers, both sides")
    p.add_argument("--variants", default="plain,uncached,cached", help="which loops to time, in order")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads per loop; 1 makes CPU-s/step immune to other load on a shared machine")
    p.add_argument("--variant", help=argparse.SUPPRESS)  # one loop in a child process
    p.add_argument("--data", help=argparse.SUPPRESS)
    args = p.parse_args()
    torch.manual_seed(0)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.variant:
        print(json.dumps(run_variant(args)))
        return
    tmp = Path(tempfile.mkdtemp(prefix="scr_ft_bench_"))
    model = args.pretrained
    if model is None:
        from scr_ft.models import build_tiny_pipeline

        model = str(tmp / "tiny")
        build_tiny_pipeline(model, full_size=args.full_size)
    data = str(make_manifest(tmp / "manifest", args.rows, args.resolution))

    from scr_ft.train.cache import cache_latents

    t0 = time.perf_counter()
    cache_latents(data, model, args.resolution, batch=32, cpu=not torch.cuda.is_available())
    cache_s = time.perf_counter() - t0
    results = {}
    for v in args.variants.split(","):
        # each loop in a fresh process: no memory or global state carried between them
        cmd = [sys.executable, __file__, "--variant", v, "--pretrained", model, "--data", data,
               *(f"--{k}={getattr(args, k)}" for k in ("resolution", "batch", "steps", "warmup", "workers"))]
        env = dict(os.environ)
        if args.threads:
            cmd.append(f"--threads={args.threads}")
            env["OMP_NUM_THREADS"] = str(args.threads)
        proc = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env)
        results[VARIANTS[v]] = json.loads(proc.stdout.strip().splitlines()[-1])
    base = None
    threads = args.threads or torch.get_num_threads()
    device = torch.cuda.get_device_name() if torch.cuda.is_available() else f"CPU, {threads} torch thread(s) per loop"
    print(f"\n{device}; {'SD-1.5-size' if args.full_size else 'tiny'} model; {args.rows} rows at "
          f"{args.resolution} px, batch {args.batch}, {args.steps - args.warmup} timed steps, "
          f"{args.workers} loader workers")
    print(f"{'':36} {'steps/s':>8} {'images/s':>9} {'ratio':>6} {'CPU-s/step':>11} {'CPU ratio':>9}")
    base_cpu = None
    for name, t in results.items():
        sps, cpu = 1.0 / statistics.median(t["wall"]), statistics.median(t["cpu"])
        base, base_cpu = base or sps, base_cpu or cpu
        print(f"{name:36} {sps:8.3f} {sps * args.batch:9.2f} {sps / base:5.2f}x {cpu:11.3f} {base_cpu / cpu:8.2f}x")
    print(f"one-off cache build: {cache_s:.1f} s for {args.rows} rows ({args.rows / cache_s:.1f} rows/s)")


if __name__ == "__main__":
    main()
