"""The LeRobot policy `scr` on the tiny export: lerobot-train's seconds per step with and without the
feature cache, and its closed-loop success beside `scr-ft probe` on the same export, demos and episodes.

    .venv/bin/python bench/lerobot_policy.py                       # speed: 3 interleaved pairs of 12 steps
    .venv/bin/python bench/lerobot_policy.py --reps 5 --steps 20 --batch 32
    .venv/bin/python bench/lerobot_policy.py --success             # and the success part (the --quick probe)
    .venv/bin/python bench/lerobot_policy.py --success --no-speed --eval-episodes 10

Run from the main env; the LeRobot side runs in .venv-lerobot (scripts/setup_lerobot_env.sh,
SCR_FT_LEROBOT_PYTHON elsewhere). Built once under --work: the tiny export (the test suite's: the
tiny random SD-like pipeline, 2 training steps at 64 px, `export_checkpoint`) and the probe's
--quick demos (light_on, camera left, 4 demos, 128 px) as a LeRobot dataset (`scr-ft probe-demos
--format lerobot`).

Speed: `lerobot-train --policy.type=scr` runs of --steps steps, plain and with
`--policy.feature_cache`, alternating which goes first per repetition, every torch/BLAS pool pinned
to --threads. The cache is filled once before (one epoch, its own run, reported as `fill`), so
the cached runs time epochs after the first. Per run: the median over its steps (the first
--warmup dropped) of lerobot's own per-step `updt_s` (forward, backward, optimiser: the encoder runs
in the forward) and `data_s` (decoding the video frames, collating, LeRobot's normaliser); then
the median and the min-max spread over runs, and the load average before and after each run.

Success (--success): `lerobot-train` for as many steps as the probe's BC epochs over the dataset at
its batch (epochs x ceil(frames / batch); the probe's learning rate, cache on), then
`scr-ft probe --policy CHECKPOINT --quick` in the lerobot env and `scr-ft probe EXPORT --quick
--demos-dir DEMOS` here: the same tasks, camera, evaluation seeds, horizon and episodes. Prints
both results.md rows; writes WORK/lerobot_policy.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LEROBOT_PYTHON = Path(os.environ.get("SCR_FT_LEROBOT_PYTHON", ROOT / ".venv-lerobot" / "bin" / "python"))
TASK, CAMERA, DEMOS, IMAGE_SIZE = "light_on", "left", 4, 128  # the franka-kitchen --quick protocol's
REPO_ID = "local/bench_light_on"
STEP = re.compile(r"step:(\d+)\S* .*?loss:([\d.]+) .*?updt_s:([\d.]+) data_s:([\d.]+)")


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _env(threads: int) -> dict[str, str]:
    pins = {k: str(threads) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    env = {**os.environ, **pins, "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(ROOT),
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    env.pop("VIRTUAL_ENV", None)
    return env


def _run(cmd: list[str], threads: int, what: str) -> str:
    proc = subprocess.run([str(c) for c in cmd], env=_env(threads), cwd=ROOT, capture_output=True, text=True,
                          check=False)
    if proc.returncode:
        raise SystemExit(f"{what} failed ({proc.returncode}): {' '.join(map(str, cmd))}\n"
                         f"{(proc.stdout + proc.stderr)[-4000:]}")
    return proc.stdout + proc.stderr


def tiny_export(work: Path) -> Path:
    """The test suite's tiny export (tests/conftest.py `exported`), built once."""
    out = work / "export" / "scr-ft-v1"
    if (out / "scr_encoder.json").is_file():
        return out
    sys.path.insert(0, str(ROOT))
    from scr_ft.export import export_checkpoint
    from scr_ft.models import build_tiny_pipeline
    from scr_ft.train.config import TrainConfig
    from scr_ft.train.launch import run_train
    from tests.synthetic import write_synthetic_manifest

    shutil.rmtree(work / "export", ignore_errors=True)
    pipe = work / "export" / "pipe"
    build_tiny_pipeline(pipe, seed=0)
    manifest = write_synthetic_manifest(work / "export" / "manifest", [8, 8])
    cfg = TrainConfig(data=str(manifest), pretrained=str(pipe), output_dir=str(work / "export" / "run"), cpu=True,
                      gpus=1, batch_size=4, resolution=64, num_workers=0, checkpoint_every=1, log_every=1,
                      report_to="none", max_steps=2, ema=True, ema_decay=0.5, learning_rate=1e-3)
    if run_train(cfg) != 0:
        raise SystemExit("the tiny export's 2 training steps failed")
    export_checkpoint(work / "export" / "run", out)
    return out


def demos(work: Path, threads: int) -> tuple[Path, Path, int]:
    """(demos folder, LeRobot dataset, frames): the probe's --quick demos, written by lerobot, once."""
    folder, dataset = work / "demos", work / "demos_lerobot"
    if not (dataset / "meta" / "info.json").is_file():
        shutil.rmtree(dataset, ignore_errors=True)
        _run([LEROBOT_PYTHON, "-m", "scr_ft.cli", "probe-demos", "--tasks", TASK, "--cameras", CAMERA,
              "--demos-per-task", str(DEMOS), "--image-size", str(IMAGE_SIZE), "--format", "lerobot",
              "--out", dataset, "--demos-dir", folder, "--repo-id", REPO_ID, "--quiet"], threads, "probe-demos")
    info = json.loads((dataset / "meta" / "info.json").read_text())
    return folder, dataset, int(info["total_frames"])


def train(export: Path, dataset: Path, out: Path, steps: int, batch: int, threads: int, extra: list[str]) -> dict:
    """One lerobot-train run; its per-step (updt_s, data_s) and losses from lerobot's log, wall seconds, loads."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [LEROBOT_PYTHON.parent / "lerobot-train", "--policy.type=scr", f"--policy.encoder={export}",
           "--policy.device=cpu", "--policy.push_to_hub=false", f"--dataset.root={dataset}",
           f"--dataset.repo_id={REPO_ID}", "--dataset.video_backend=pyav", f"--steps={steps}",
           f"--batch_size={batch}", "--num_workers=0", f"--save_freq={steps}", "--log_freq=1", "--eval_freq=0",
           "--wandb.enable=false", f"--output_dir={out}", *extra]
    load0, t0 = _load(), time.perf_counter()
    log = _run(cmd, threads, "lerobot-train")
    wall = time.perf_counter() - t0
    steps_seen = {int(m[1]): (float(m[3]), float(m[4])) for m in STEP.finditer(log)}
    losses = {int(m[1]): float(m[2]) for m in STEP.finditer(log)}
    if len(steps_seen) != steps:
        raise SystemExit(f"lerobot-train logged {len(steps_seen)} of {steps} steps:\n{log[-3000:]}")
    return {"steps": [steps_seen[k] for k in sorted(steps_seen)], "loss": [losses[k] for k in sorted(losses)],
            "wall_s": round(wall, 1),
            "load_before": load0, "load_after": _load()}


def _summary(runs: list[dict], warmup: int) -> dict:
    """Median and min-max over runs of each run's median per-step update, data and total seconds."""
    out = {}
    for name, pick in (("updt_s", lambda s: s[0]), ("data_s", lambda s: s[1]), ("step_s", lambda s: s[0] + s[1])):
        per_run = [statistics.median(pick(s) for s in r["steps"][warmup:]) for r in runs]
        out[name] = {"median": round(statistics.median(per_run), 4), "min": round(min(per_run), 4),
                     "max": round(max(per_run), 4), "runs": [round(v, 4) for v in per_run]}
    out["wall_s"] = [r["wall_s"] for r in runs]
    out["load"] = [(r["load_before"], r["load_after"]) for r in runs]
    return out


def speed(args, export: Path, dataset: Path, frames: int) -> dict:
    work, cache = Path(args.work), Path(args.work) / "feature_cache"
    shutil.rmtree(cache, ignore_errors=True)
    flag = [f"--policy.feature_cache={cache}"]
    fill_steps = math.ceil(frames / args.batch)  # one epoch: the shuffled loader serves every frame once
    fill = train(export, dataset, work / "train_fill", fill_steps, args.batch, args.threads, flag)
    print(f"fill: {fill_steps} steps (one epoch of {frames} frames) with the cache filling, per step "
          f"{[round(u + d, 3) for u, d in fill['steps']]} s, load {fill['load_before']} -> {fill['load_after']}",
          flush=True)
    runs: dict[str, list[dict]] = {"plain": [], "cached": []}
    for rep in range(args.reps):
        order = ("plain", "cached") if rep % 2 == 0 else ("cached", "plain")
        for name in order:
            r = train(export, dataset, work / f"train_{name}", args.steps, args.batch, args.threads,
                      flag if name == "cached" else [])
            runs[name].append(r)
            med = statistics.median(u + d for u, d in r["steps"][args.warmup:])
            print(f"rep {rep} {name:6s}: median {med:.3f} s/step over steps {args.warmup + 1}-{args.steps}, "
                  f"wall {r['wall_s']} s, load {r['load_before']} -> {r['load_after']}", flush=True)
    result = {name: _summary(rs, args.warmup) for name, rs in runs.items()}
    result["fill"] = {"steps": fill_steps, "step_s": [round(u + d, 4) for u, d in fill["steps"]],
                      "load": (fill["load_before"], fill["load_after"])}
    p, c = result["plain"]["step_s"], result["cached"]["step_s"]
    result["plain_over_cached"] = round(p["median"] / c["median"], 2)
    print(f"\nlerobot-train s/step (batch {args.batch}, {args.threads} thread(s), median over {args.reps} runs "
          f"[min-max]):")
    for name in ("plain", "cached"):
        r = result[name]
        print(f"  {name:6s}: step {r['step_s']['median']:.3f} [{r['step_s']['min']:.3f}-{r['step_s']['max']:.3f}]"
              f"  updt {r['updt_s']['median']:.3f}  data {r['data_s']['median']:.3f}  loads {r['load']}")
    print(f"  plain / cached: {result['plain_over_cached']}x", flush=True)
    return result


def _row(md: Path, label: str) -> str:
    return next((line for line in md.read_text().splitlines() if line.startswith(f"| {label} |")), "(no row)")


def success(args, export: Path, folder: Path, dataset: Path, frames: int) -> dict:
    from scr_ft.probe.config import ProbeConfig

    work = Path(args.work)
    quick = ProbeConfig.quick()
    episodes = args.eval_episodes or quick.eval_episodes
    steps = quick.epochs * math.ceil(frames / quick.batch_size)
    settings = [f"eval_episodes={episodes}", f"parallel_envs={min(episodes, 8)}", "video_episodes=0",
                f"cpu_threads={args.threads}"]
    t0, load0 = time.perf_counter(), _load()
    trained = train(export, dataset, work / "train_success", steps, quick.batch_size, args.threads,
                    [f"--policy.optimizer_lr={quick.learning_rate}", f"--policy.feature_cache={work / 'feature_cache'}"])
    ckpt = work / "train_success" / "checkpoints" / "last" / "pretrained_model"
    policy_out, probe_out = work / "probe_policy", work / "probe_bc"
    for d in (policy_out, probe_out):
        shutil.rmtree(d, ignore_errors=True)
    _run([LEROBOT_PYTHON, "-m", "scr_ft.cli", "probe", "--policy", ckpt, "--quick", "--out", policy_out, *settings],
         args.threads, "probe --policy")
    t1 = time.perf_counter()
    _run([sys.executable, "-m", "scr_ft.cli", "probe", export, "--quick", "--demos-dir", folder, "--out", probe_out,
          *settings], args.threads, "probe")
    t2 = time.perf_counter()
    docs = {k: json.loads((d / "results.json").read_text()) for k, d in (("lerobot", policy_out), ("probe", probe_out))}
    out = {"train_steps": steps, "batch": quick.batch_size, "learning_rate": quick.learning_rate,
           "eval_episodes": episodes, "horizon": quick.horizon,
           "lerobot": [r["best_success"] for r in docs["lerobot"]["runs"]],
           "probe": {r["encoder"]: r["best_success"] for r in docs["probe"]["runs"]},
           "lerobot_row": _row(policy_out / "results.md", "lerobot-scr"), "probe_md": (probe_out / "results.md")
           .read_text(), "seconds": {"lerobot_train_and_eval": round(t1 - t0, 1), "probe": round(t2 - t1, 1)},
           "load": (load0, _load()), "lerobot_loss_first_last": (trained["loss"][0], trained["loss"][-1]),
           "probe_loss_last": [h["loss"] for r in docs["probe"]["runs"] for h in r["history"]][-1:]}
    print(f"\nsuccess on {TASK}/{CAMERA}, {episodes} episodes, horizon {quick.horizon} (load {out['load']}):")
    print(f"  LeRobot scr policy ({steps} lerobot-train steps of batch {quick.batch_size}, loss "
          f"{out['lerobot_loss_first_last'][0]} -> {out['lerobot_loss_first_last'][1]}): {out['lerobot']}")
    print(f"    {out['lerobot_row']}")
    print(f"  scr-ft probe (BC, {quick.epochs} epochs, seeds {list(quick.seeds)}, last loss {out['probe_loss_last']}): "
          f"{out['probe']}")
    print("    " + "\n    ".join(line for line in out["probe_md"].splitlines() if line.startswith("|")), flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", default="/tmp/scr_ft_lerobot_bench")
    ap.add_argument("--reps", type=int, default=3, help="interleaved (plain, cached) pairs")
    ap.add_argument("--steps", type=int, default=12, help="lerobot-train steps per timed run")
    ap.add_argument("--warmup", type=int, default=2, help="first steps of each run left out of its median")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--threads", type=int, default=1, help="torch / OpenMP / BLAS threads of every process")
    ap.add_argument("--success", action="store_true", help="also train to the probe's epochs and evaluate both")
    ap.add_argument("--no-speed", action="store_true", help="skip the timing part")
    ap.add_argument("--eval-episodes", type=int, default=0, help="evaluation episodes (0: the --quick protocol's)")
    args = ap.parse_args()
    if not LEROBOT_PYTHON.exists():
        raise SystemExit(f"no lerobot env at {LEROBOT_PYTHON}: bash scripts/setup_lerobot_env.sh")
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    export = tiny_export(work)
    folder, dataset, frames = demos(work, args.threads)
    print(f"export {export}; dataset {dataset} ({frames} frames); {os.cpu_count()} cores; load {_load()}", flush=True)
    result: dict = {"export": str(export), "dataset": str(dataset), "frames": frames, "batch": args.batch,
                    "threads": args.threads, "cores": os.cpu_count()}
    if not args.no_speed:
        result["speed"] = speed(args, export, dataset, frames)
    if args.success:
        result["success"] = success(args, export, folder, dataset, frames)
    (work / "lerobot_policy.json").write_text(json.dumps(result, indent=1))
    print(f"\nwrote {work / 'lerobot_policy.json'}")


if __name__ == "__main__":
    main()
