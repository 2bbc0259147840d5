"""One GPU check of the training and encoder speed, sized to finish in ~8 minutes on an H100/H200.

    bash bench/gpu_check.sh                  # on the GPU machine (installs carried wheels first)
    bash bench/gpu_check.sh --dry-run        # anywhere: every import, argument and code path, tiny, on CPU

(a) the bare U-Net step: random-init SD-1.5 U-Net, bf16 autocast, fused AdamW, the recipe's own
    `denoising_loss` on random latents (4x32x32) and text states (77x768), micro-batch 32/64/128,
    plain and `channels_last`, and `torch.compile` at one micro-batch; images/s, TFLOP/s, MFU
    against the card's dense bf16 peak, peak memory.
(b) `scr-ft train` itself: a full-size random-init SD-1.5 pipeline saved to disk, a synthetic
    256 px manifest, the default latent cache (built by the run), `--steps` optimizer steps at
    one micro-batch; images/s (median of metrics.jsonl after warm-up) against (a) at that
    micro-batch. Goal: >= 0.9x the bare loop, >= 40 % MFU.
(c) the SCR encoder, fp16, batch 32: images/s and peak memory.
(d) one probe in closed loop: (b)'s full-size random-init SD-1.5 pipeline as the `scr` encoder
    (fp16), Meta-World's first task x its camera x one BC seed at 256 px, MuJoCo rendering through
    EGL on the GPU, `--probe-demos` demos, `--probe-epochs` epochs, one evaluation of
    `--probe-episodes` episodes to the suite's horizon; each stage's seconds (results.json
    `seconds`), closed-loop steps/s, and the hours the full Meta-World protocol's 1.875 M closed-loop
    steps take at that rate. Skipped (with the reason) when the simulator does not import
    (`bash bench/gpu_check.sh --download-wheels` fetches its wheels into .whl-probe/).
(e) the memory model behind the default micro-batch (scr_ft/train/memory.py): for plain and
    gradient-checkpointed bf16 steps, the micro-batch the model fits on this card and two below
    it, each run as two accumulated micro-batches and an AdamW step (the model's worst case:
    gradients, moments and activations alive together); measured peak memory against the
    model's estimate, and whether the model's choice ran without running out of memory.
Prints one JSON line per measurement, then a table; `--json PATH` writes them all.
MFU counts 537 GFLOP per image (SD-1.5 U-Net forward + backward at 256 px, torch FlopCounterMode).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

GFLOP_PER_IMAGE = 537.0
PEAK_TFLOPS = {"H100": 989.0, "H200": 989.0, "A100": 312.0}  # dense bf16


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dry-run", action="store_true",
                   help="check imports and arguments and run every part tiny on CPU (no GPU needed)")
    p.add_argument("--micro", type=int, nargs="+", default=[32, 64, 128], help="(a) micro-batches")
    p.add_argument("--compile-micro", type=int, default=64, help="(a) micro-batch timed with torch.compile (0: skip)")
    p.add_argument("--steps", type=int, default=10, help="(a) timed steps per setting")
    p.add_argument("--warmup", type=int, default=3, help="(a) untimed steps per setting")
    p.add_argument("--train-steps", type=int, default=30, help="(b) optimizer steps of scr-ft train")
    p.add_argument("--train-micro", type=int, default=64, help="(b) micro-batch (= global batch, 1 GPU)")
    p.add_argument("--train-warmup", type=int, default=5, help="(b) logged steps left out of the median")
    p.add_argument("--encoder-batch", type=int, default=32, help="(c) batch")
    p.add_argument("--encoder-iters", type=int, default=10, help="(c) timed calls")
    p.add_argument("--probe-demos", type=int, default=5, help="(d) expert demos of the task")
    p.add_argument("--probe-epochs", type=int, default=10, help="(d) BC epochs")
    p.add_argument("--probe-episodes", type=int, default=5, help="(d) closed-loop episodes (in lockstep)")
    p.add_argument("--compile-after-s", type=float, default=330,
                   help="skip the torch.compile settings when (a)-(c) took longer than this")
    p.add_argument("--peak-tflops", type=float, help="dense bf16 peak of the card (default: by its name)")
    p.add_argument("--workdir", help="where the full-size pipeline and the manifest go (default: a temp folder)")
    p.add_argument("--json", help="also write every result to this file")
    args = p.parse_args(argv)
    for name in ("steps", "train_steps", "encoder_batch", "encoder_iters", "probe_demos", "probe_epochs",
                 "probe_episodes"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if any(m < 1 for m in args.micro) or args.train_micro < 1 or args.compile_micro < 0:
        p.error("micro-batches must be >= 1 (--compile-micro 0 skips compile)")
    if args.train_warmup >= args.train_steps:
        p.error("--train-warmup must be below --train-steps")
    if args.dry_run:  # the same code paths, sized for a CPU
        args.micro, args.compile_micro, args.steps, args.warmup = [2], 0, 1, 1
        args.train_steps, args.train_micro, args.train_warmup = 3, 2, 1
        args.encoder_batch, args.encoder_iters = 2, 1
        args.probe_demos, args.probe_epochs, args.probe_episodes = 2, 1, 2
    return args


def check_imports() -> dict[str, str]:
    """Import everything the check uses; a missing package fails here, before any GPU time."""
    import accelerate
    import diffusers
    import safetensors
    import torch
    import torch._dynamo
    import transformers

    import scr_ft
    from scr_ft.encoder import SCREncoder  # noqa: F401
    from scr_ft.models import build_tiny_pipeline, sd15_unet_config  # noqa: F401
    from scr_ft.models.tokenizer import find_bpe_file
    from scr_ft.train.config import TrainConfig  # noqa: F401
    from scr_ft.train.launch import run_train  # noqa: F401
    from scr_ft.train.metrics import read_metrics  # noqa: F401
    from scr_ft.train.objective import denoising_loss  # noqa: F401
    from tests.synthetic import write_synthetic_manifest  # noqa: F401

    find_bpe_file()  # the tokenizer's vocabulary (open_clip_torch wheel)
    return {m.__name__: getattr(m, "__version__", "?")
            for m in (torch, diffusers, accelerate, transformers, safetensors, scr_ft)}


def emit(results: list[dict], record: dict) -> None:
    print(json.dumps(record), flush=True)
    results.append(record)


def bare_step(unet, sched, opt, micro: int, steps: int, warmup: int, device, dtype, channels_last: bool,
              step_fn=None) -> dict:
    """(a) images/s of the bare U-Net training step at one micro-batch."""
    import torch

    from scr_ft.train.objective import denoising_loss

    cuda = device.type == "cuda"
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    latents = torch.randn(micro, 4, 32, 32, device=device).contiguous(memory_format=fmt)
    text = torch.randn(micro, 77, unet.config.cross_attention_dim, device=device)
    gen = torch.Generator(device=device).manual_seed(0)
    model = step_fn or unet
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    for i in range(warmup + steps):
        if i == warmup:
            if cuda:
                torch.cuda.synchronize()
            t0 = time.perf_counter()
        with torch.autocast(device.type, dtype=dtype, enabled=cuda):
            loss = denoising_loss(model, sched, latents, text, gen)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(unet.parameters(), 1.0)
        opt.step()
        opt.zero_grad(set_to_none=True)
    if cuda:
        torch.cuda.synchronize()
    dt = time.perf_counter() - t0
    return {"images_per_s": micro * steps / dt, "step_s": dt / steps, "loss": float(loss),
            "peak_mem_gib": torch.cuda.max_memory_allocated() / 2**30 if cuda else None}


def a_settings(args, compiled: bool) -> list[tuple[int, str]]:
    if compiled:  # last: compiling is the slowest and least predictable part
        return [(args.compile_micro, "compile"), (args.compile_micro, "compile+channels_last")] if args.compile_micro else []
    return [(m, "plain") for m in args.micro] + [(m, "channels_last") for m in args.micro]


def part_a(args, device, dtype, peak, results, settings) -> dict[tuple[int, str], float]:
    import torch
    from diffusers import DDPMScheduler, UNet2DConditionModel

    from scr_ft.models import sd15_unet_config
    from scr_ft.models.tiny import SD15_SCHEDULER

    cfg = sd15_unet_config() if device.type == "cuda" else _tiny_unet_config()
    sched = DDPMScheduler(**{k: v for k, v in SD15_SCHEDULER.items() if k not in ("skip_prk_steps", "set_alpha_to_one")})
    rates = {}
    for micro, variant in settings:
        torch.manual_seed(0)
        with device:  # initialise on the GPU: building 860 M parameters on the CPU takes seconds each time
            unet = UNet2DConditionModel.from_config(cfg).train()
        if "channels_last" in variant:
            unet = unet.to(memory_format=torch.channels_last)
        opt = torch.optim.AdamW(unet.parameters(), lr=1e-4, fused=device.type == "cuda")
        step_fn = torch.compile(unet) if "compile" in variant else None
        record = {"part": "a", "micro_batch": micro, "variant": variant}
        try:
            record.update(bare_step(unet, sched, opt, micro, args.steps, args.warmup, device, dtype,
                                    "channels_last" in variant, step_fn))
        except torch.cuda.OutOfMemoryError:
            record["error"] = "out of memory"
        if "images_per_s" in record and device.type == "cuda":  # the FLOP count is SD-1.5's
            record["tflops"] = record["images_per_s"] * GFLOP_PER_IMAGE / 1e3
            record["mfu"] = record["tflops"] / peak if peak else None
        if "images_per_s" in record:
            rates[(micro, variant)] = record["images_per_s"]
        emit(results, record)
        del unet, opt, step_fn
        if device.type == "cuda":
            torch.cuda.empty_cache()
    return rates


def _tiny_unet_config() -> dict:
    from scr_ft.models import build_tiny_pipeline

    return dict(build_tiny_pipeline(None).unet.config)


def part_b(args, device, work: Path, peak, bare: dict, results) -> None:
    import torch

    from scr_ft.models import build_tiny_pipeline
    from scr_ft.train.config import TrainConfig
    from scr_ft.train.launch import run_train
    from scr_ft.train.metrics import read_metrics
    from tests.synthetic import write_synthetic_manifest

    cuda = device.type == "cuda"
    model = work / ("sd15_random" if cuda else "tiny")
    t0 = time.perf_counter()
    if not (model / "model_index.json").is_file():
        build_tiny_pipeline(model, seed=0, full_size=cuda)
    build_s = time.perf_counter() - t0
    resolution = 256 if cuda else 64
    rows = args.train_micro * args.train_steps
    data = write_synthetic_manifest(work / f"manifest-{rows}", [min(512, rows - i) for i in range(0, rows, 512)],
                                    image_size=resolution)
    out = Path(tempfile.mkdtemp(dir=work, prefix="run-"))
    cfg = TrainConfig(data=str(data), pretrained=str(model), output_dir=str(out), gpus=1, cpu=not cuda,
                      max_steps=args.train_steps, batch_size=args.train_micro, micro_batch_size=args.train_micro,
                      resolution=resolution, num_workers=4 if cuda else 0, log_every=1, report_to="none",
                      checkpoint_every=10**6, mixed_precision="bf16" if cuda else "no")
    cfg.validate()
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    rc = run_train(cfg)
    wall = time.perf_counter() - t0
    metrics = [m for m in read_metrics(out / "metrics.jsonl") if "images_per_s" in m]
    steady = [m["images_per_s"] for m in metrics[args.train_warmup:]]
    ips = statistics.median(steady) if steady else None
    base = bare.get((args.train_micro, "plain"))
    record = {"part": "b", "rc": rc, "micro_batch": args.train_micro, "steps": args.train_steps,
              "images_per_s": ips, "vs_bare": ips / base if ips and base else None,
              "tflops": ips * GFLOP_PER_IMAGE / 1e3 if ips and cuda else None,
              "mfu": ips * GFLOP_PER_IMAGE / 1e3 / peak if ips and peak and cuda else None,
              "wall_s_including_cache_and_load": wall, "pipeline_build_s": build_s,
              "peak_mem_gib": torch.cuda.max_memory_allocated() / 2**30 if cuda else None}
    emit(results, record)
    if rc != 0 or ips is None:
        raise SystemExit(f"scr-ft train failed (rc {rc}) or logged no images_per_s")


def part_c(args, device, work: Path, results) -> None:
    import torch

    from scr_ft.encoder import SCREncoder

    cuda = device.type == "cuda"
    model = work / ("sd15_random" if cuda else "tiny")
    enc = SCREncoder.from_pretrained(str(model), device=device, dtype="fp16" if cuda else "fp32")
    images = torch.rand(args.encoder_batch, 3, 256, 256, device=device)
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    with torch.no_grad():
        enc(images)
        if cuda:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(args.encoder_iters):
            features = enc(images)
        if cuda:
            torch.cuda.synchronize()
    dt = time.perf_counter() - t0
    emit(results, {"part": "c", "batch": args.encoder_batch, "dtype": "fp16" if cuda else "fp32",
                   "images_per_s": args.encoder_batch * args.encoder_iters / dt, "feature_shape": list(features.shape),
                   "peak_mem_gib": torch.cuda.max_memory_allocated() / 2**30 if cuda else None})


def part_d(args, device, work: Path, results) -> None:
    """(d) the closed-loop probe stage; its costs per stage and the full protocol's hours they imply."""
    from scr_ft.probe import ProbeConfig
    from scr_ft.probe.envs.suites import get_suite
    from scr_ft.probe.features import EncoderSpec
    from scr_ft.probe.run import run_probe

    suite = get_suite("metaworld")
    missing = suite.sim_available()
    if missing is not None:
        emit(results, {"part": "d", "error": f"skipped, no simulator: {missing}"})
        return
    cuda = device.type == "cuda"
    full = ProbeConfig.for_suite("metaworld")
    overrides = {} if cuda else {"image_size": 64, "encoder_resolution": 64, "horizon": 20}  # the dry run: tiny
    cfg = ProbeConfig.for_suite("metaworld", tasks=full.tasks[:1], seeds=full.seeds[:1], demos_per_task=args.probe_demos,
                                epochs=args.probe_epochs, eval_every=args.probe_epochs,
                                eval_episodes=args.probe_episodes, parallel_envs=args.probe_episodes, video_episodes=0,
                                out=str(work / "probe"), device=device.type, **overrides)
    model = work / ("sd15_random" if cuda else "tiny")  # written by (b)
    t0 = time.perf_counter()
    result = run_probe(EncoderSpec("scr", str(model), name="sd15-random"), cfg, progress=False)
    wall = time.perf_counter() - t0
    sec = result.seconds
    steps = cfg.eval_episodes * cfg.horizon  # Meta-World episodes run to the horizon
    rate = steps / sec["eval"] if sec["eval"] else None
    full_steps = len(full.tasks) * len(full.cameras) * len(full.seeds) * (full.epochs // full.eval_every) \
        * full.eval_episodes * full.horizon
    emit(results, {"part": "d", "suite": "metaworld", "task": cfg.tasks[0], "camera": cfg.cameras[0],
                   "image_size": cfg.image_size, "seconds": {k: round(v, 2) for k, v in sec.items()},
                   "wall_s": round(wall, 1), "closed_loop_steps": steps, "closed_loop_steps_per_s": rate,
                   "images_per_s": rate, "full_protocol_closed_loop_steps": full_steps,
                   "full_protocol_eval_hours_at_this_rate": full_steps / rate / 3600 if rate else None,
                   "success": result.rows[0].best_success})


def part_e(args, device, results) -> None:
    """(e) peak memory of accumulated bf16 steps against the memory model's estimate."""
    import torch
    from diffusers import DDPMScheduler, UNet2DConditionModel

    from scr_ft.models import sd15_unet_config
    from scr_ft.models.tiny import SD15_SCHEDULER
    from scr_ft.train.memory import GIB, sd15_memory_model
    from scr_ft.train.objective import denoising_loss

    cuda = device.type == "cuda"
    cfg = sd15_unet_config() if cuda else _tiny_unet_config()
    sched = DDPMScheduler(**{k: v for k, v in SD15_SCHEDULER.items() if k not in ("skip_prk_steps", "set_alpha_to_one")})
    if cuda:
        torch.cuda.empty_cache()
        free, total = torch.cuda.mem_get_info()
    else:
        free, total = 24 * 10**9, 24 * 10**9  # the dry run: a nominal card, the tiny U-Net
    for ckpt in (False, True):
        torch.manual_seed(0)
        with device:
            unet = UNet2DConditionModel.from_config(cfg).train()
        params = sum(p.numel() for p in unet.parameters())
        model = sd15_memory_model("bf16", ckpt, 256, params)
        fits = model.largest_micro(free)
        if ckpt:
            unet.enable_gradient_checkpointing()
        opt = torch.optim.AdamW(unet.parameters(), lr=1e-4, fused=cuda)
        for micro in sorted({max(1, fits), max(1, fits // 2), max(1, fits // 4)}, reverse=True)[: 1 if not cuda else 3]:
            micro = min(micro, 2) if not cuda else micro
            record = {"part": "e", "checkpointing": ckpt, "micro_batch": micro, "model_fits": fits,
                      "free_gib": round(free / GIB, 2), "total_gib": round(total / GIB, 2),
                      "model_estimate_gib": round(model.bytes_at(micro) / GIB, 2)}
            latents = torch.randn(micro, 4, 32, 32, device=device)
            text = torch.randn(micro, 77, unet.config.cross_attention_dim, device=device)
            gen = torch.Generator(device=device).manual_seed(0)
            if cuda:
                torch.cuda.reset_peak_memory_stats()
            t0, loss = time.perf_counter(), None
            try:
                for _ in range(2):  # two accumulated micro-batches, then the step
                    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cuda):
                        loss = denoising_loss(unet, sched, latents, text, gen)
                    (loss / 2).backward()
                opt.step()
                opt.zero_grad(set_to_none=False)  # keep the gradients: the next step's first backward has them
                if cuda:
                    torch.cuda.synchronize()
                record["images_per_s"] = 2 * micro / (time.perf_counter() - t0)
                if cuda:
                    record["peak_mem_gib"] = round(torch.cuda.max_memory_allocated() / GIB, 2)
                    record["peak_over_estimate"] = round(record["peak_mem_gib"] / record["model_estimate_gib"], 3)
            except torch.cuda.OutOfMemoryError:
                record["error"] = "out of memory"
            del loss
            emit(results, record)
        del unet, opt
        if cuda:
            torch.cuda.empty_cache()


def table(results: list[dict], name: str, peak) -> None:
    print(f"\n{name}; dense bf16 peak {peak} TFLOP/s")
    print("| part | setting | images/s | TFLOP/s | MFU | vs bare | peak GiB |")
    print("|---|---|---:|---:|---:|---:|---:|")

    def f(v, fmt):
        return format(v, fmt) if isinstance(v, (int, float)) else "-"

    for r in results:
        if r["part"] == "a":
            setting = f"U-Net step, micro {r['micro_batch']}, {r['variant']}"
        elif r["part"] == "b":
            setting = f"scr-ft train, micro {r['micro_batch']}, {r['steps']} steps"
        elif r["part"] == "e":
            setting = (f"memory model, bf16 {'checkpointing' if r['checkpointing'] else 'plain'}, micro "
                       f"{r['micro_batch']} (model fits {r['model_fits']} in {r['free_gib']} GiB free; estimate "
                       f"{r['model_estimate_gib']} GiB)")
        elif r["part"] == "d":
            setting = (f"probe closed loop, {r['task']} x {r['camera']}, {r['closed_loop_steps']} steps (images/s = steps/s)"
                       f" (stage s: {r['seconds']}; full protocol eval "
                       f"{f(r['full_protocol_eval_hours_at_this_rate'], '.2f')} h)" if "seconds" in r else "probe")
        else:
            setting = f"encoder {r['dtype']}, batch {r['batch']}"
        mfu = f"{100 * r['mfu']:.1f} %" if isinstance(r.get("mfu"), float) else "-"
        print(f"| {r['part']} | {setting} | {f(r.get('images_per_s'), '.1f')} | {f(r.get('tflops'), '.0f')} | {mfu} "
              f"| {f(r.get('vs_bare'), '.2f')} | {f(r.get('peak_mem_gib'), '.1f')} |" + (f" {r['error']}" if "error" in r else ""))


def main(argv=None) -> int:
    args = parse_args(argv)
    versions = check_imports()
    import torch

    if not args.dry_run and not torch.cuda.is_available():
        sys.exit("bench/gpu_check.py needs a CUDA GPU (use --dry-run to check it on CPU)")
    device = torch.device("cpu" if args.dry_run else "cuda")
    name = torch.cuda.get_device_name() if device.type == "cuda" else "CPU (dry run)"
    peak = args.peak_tflops or next((v for k, v in PEAK_TFLOPS.items() if k in name), None)
    print(json.dumps({"device": name, "peak_tflops": peak, "versions": versions, "dry_run": args.dry_run}), flush=True)
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    work = Path(args.workdir or tempfile.mkdtemp(prefix="scr_ft_gpu_check_"))
    results: list[dict] = []
    t0 = time.perf_counter()
    bare = part_a(args, device, torch.bfloat16, peak, results, a_settings(args, compiled=False))
    part_b(args, device, work, peak, bare, results)
    part_c(args, device, work, results)
    try:
        part_d(args, device, work, results)
    except Exception as e:
        if args.dry_run:
            raise
        emit(results, {"part": "d", "error": f"{type(e).__name__}: {e}"})
    part_e(args, device, results)
    if time.perf_counter() - t0 < args.compile_after_s:
        part_a(args, device, torch.bfloat16, peak, results, a_settings(args, compiled=True))
    elif args.compile_micro:
        print(f"skipped torch.compile: {time.perf_counter() - t0:.0f} s spent, over --compile-after-s", flush=True)
    table(results, name, peak)
    print(f"total {time.perf_counter() - t0:.0f} s")
    best = max((r for r in results if r["part"] == "b"), key=lambda r: r["images_per_s"] or 0)
    if best["images_per_s"] and device.type == "cuda":
        print(f"paper run (5000 x 512 images) at {best['images_per_s']:.0f} img/s: "
              f"{5000 * 512 / best['images_per_s'] / 60:.0f} min on one GPU, "
              f"{5000 * 512 / best['images_per_s'] / 120:.0f} min on two")
    if args.json:
        Path(args.json).write_text(json.dumps({"device": name, "versions": versions, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
