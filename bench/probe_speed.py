"""The five-encoder small-protocol probe on this tree and on a reference checkout, side by side.

    python bench/probe_speed.py                          # reference 62858b0 (a git worktree under --work)
    python bench/probe_speed.py --ref-repo /work/ref62   # an existing checkout of the reference
    python bench/probe_speed.py --quick                  # a shorter probe (see QUICK), same comparison

Both trees run the same command (`scr-ft probe MODEL --protocol small --encoder
scr,random,pixels,blind,state`, MODEL the tiny random-init SD-like model this script saves once,
the flags in FIXED; `--quick` adds QUICK), each from its own root in a fresh output folder (so
demos and features are computed in both), alternating which goes first per repetition. Printed
(and written to WORK/probe_speed.json): per tree and repetition each stage's seconds from
results.json (`seconds`), the wall and CPU seconds of the whole command (CPU: user + sys of it and
its children, which is what a loaded machine changes least), the load average before and after;
per stage the median ratio reference / this tree; and every encoder's success per seed from both
trees side by side. `--no-ref` runs this tree alone.

Then each stage's distance from its floor, for this tree's first run (`floors`):
- evaluation: the frames it rendered (results.json `eval_frames`) x the ms a frame of the same camera
  and size costs with as many renderers side by side as the probe had env workers
  (`bench/render_floor.py`'s `side_by_side`, measured now), / the workers: the wall time no
  evaluation rendering the same frames on these cores can beat. The rest of an evaluation step
  (physics, the encoder's forward, the policy, the pipes to the workers) is what the ratio shows.
- BC: its arithmetic floor = the FLOPs of its matmuls and convolutions (one epoch of each
  encoder x task x camera's jobs through `train_bc_many`, counted by torch's FlopCounterMode,
  x epochs) / the float32 matmul throughput measured now with as many threads side by side (one
  torch thread each) as BC trains stacks in (`bc_threads`, at most the jobs). Elementwise ops,
  Adam, the gather of batches and Python are above the floor, which is what the ratio shows.
Both floors are measured on the loaded machine they are compared on, so load moves them together.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ENCODERS = "scr,random,pixels,blind,state"
FIXED = ["--protocol", "small", "--encoder", ENCODERS]
# fewer demos, epochs and episodes (the ratio of each stage still compares like with like)
QUICK = ["--demos-per-task", "6", "--epochs", "20", "--eval-every", "20", "--eval-episodes", "4"]
STAGES = ("demos", "load", "features", "envs", "train", "eval", "report")


def _load() -> float:
    return os.getloadavg()[0]


def _ref_checkout(args) -> Path:
    if args.ref_repo:
        return Path(args.ref_repo).resolve()
    path = Path(args.work).resolve() / f"ref-{args.ref}"
    if not (path / "scr_ft").is_dir():
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), args.ref], check=True)
    return path


def _model(work: Path) -> Path:
    path = work / "tiny_model"
    if not (path / "model_index.json").is_file():
        sys.path.insert(0, str(ROOT))
        from scr_ft.models import build_tiny_pipeline

        build_tiny_pipeline(path, seed=0)
    return path


def run_once(tree: Path, model: Path, out: Path, extra: list[str]) -> dict:
    """One probe command from `tree`'s root; its stage seconds, wall and CPU seconds, load, success per seed."""
    cmd = [sys.executable, "-m", "scr_ft.cli", "probe", str(model), *FIXED, *extra, "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(tree)}
    before, load0, t0 = resource.getrusage(resource.RUSAGE_CHILDREN), _load(), time.perf_counter()
    proc = subprocess.run(cmd, check=False, cwd=tree, env=env, capture_output=True, text=True)
    wall, after = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode:
        raise SystemExit(f"{tree}: probe failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    doc = json.loads((out / "results.json").read_text())
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    success = {}
    for r in doc["runs"]:
        success.setdefault(r["encoder"], {})[str(r["seed"])] = r["best_success"]
    return {"tree": str(tree), "seconds": {k: round(doc["seconds"].get(k, 0.0), 1) for k in STAGES},
            "wall_s": round(wall, 1), "cpu_s": round(cpu, 1), "load_before": round(load0, 2),
            "load_after": round(_load(), 2), "success": success}


def matmul_gflops(threads: int, seconds: float = 1.5) -> float:
    """float32 matmul GFLOP/s of `threads` Python threads side by side, one torch thread each (as BC's stacks)."""
    from concurrent.futures import ThreadPoolExecutor

    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    a, b = torch.randn(256, 1024), torch.randn(1024, 1024)

    def work(_):
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            a @ b
            n += 1
        return n

    try:
        with ThreadPoolExecutor(threads) as pool:
            t0 = time.perf_counter()
            done = sum(pool.map(work, range(threads)))
            wall = time.perf_counter() - t0
    finally:
        torch.set_num_threads(before)
    return done * 2 * 256 * 1024 * 1024 / wall / 1e9


def bc_flops(doc: dict, model: Path) -> tuple[float, int]:
    """(FLOPs of the probe's BC, most jobs trained at once): one epoch of each encoder x task x camera's
    jobs under FlopCounterMode (matmuls and convolutions), x epochs."""
    from torch.utils.flop_counter import FlopCounterMode

    from scr_ft.probe.bc import train_bc_many
    from scr_ft.probe.envs.demos import DemoSet
    from scr_ft.probe.envs.suites import get_suite
    from scr_ft.probe.features import EncoderSpec, FeatureEncoder, demo_features

    cfg = doc["config"]
    demos, total, most = DemoSet(cfg["demos_dir"]), 0.0, 1
    seeds = {}
    for r in doc["runs"]:
        seeds.setdefault(r["encoder"], set()).add(r["seed"])
    for ident in doc["encoders"]:
        kind = ident["kind"]
        spec = EncoderSpec(kind=kind, path="" if kind in ("state", "pixels", "blind") else str(model), name=ident["name"],
                           preset=get_suite(cfg["suite"]).preset)
        enc = FeatureEncoder(spec, device="cpu")
        comp = cfg["compression_dim"] or enc.compression_dim or 2048
        cams = cfg["cameras"] if enc.is_image else [None]
        for task in cfg["tasks"]:
            jobs = [(demo_features(enc, demos, task, cam, cfg["cache_dir"], limit=cfg["demos_per_task"]), seed)
                    for cam in cams for seed in sorted(seeds[ident["name"]])]
            most = max(most, len(jobs))
            with FlopCounterMode(display=False) as counter:
                train_bc_many(jobs, 1, cfg["batch_size"], cfg["learning_rate"], cfg["hidden"], comp, device="cpu",
                              hidden_layers=cfg["hidden_layers"], activation=cfg["activation"],
                              history=cfg["history"], lr_schedule=cfg["lr_schedule"], head_norm=cfg["head_norm"],
                              threads=1)
            total += counter.get_total_flops() * cfg["epochs"]
    return total, most


def floors(out: Path, model: Path, tree: Path) -> dict:
    """`tree`'s evaluation and BC seconds over their floors (see the module's docstring)."""
    sys.path[:0] = [str(tree), str(Path(__file__).resolve().parent)]
    from render_floor import side_by_side

    doc = json.loads((out / "results.json").read_text())
    cfg, sec = doc["config"], doc["seconds"]
    frames, workers = doc.get("eval_frames"), max(1, cfg["env_workers"])
    if frames is None:
        raise SystemExit(f"{out}/results.json has no eval_frames: run this bench from a tree that records them")
    load0 = _load()
    ms = side_by_side(cfg["cameras"][0], cfg["image_size"], 60, workers, parts=("scene",))["scene"]
    eval_floor = frames * ms / 1000 / workers
    flops, jobs = bc_flops(doc, model)
    threads = max(1, min(cfg["bc_threads"], jobs))
    gflops = matmul_gflops(threads)
    bc_floor = flops / (gflops * 1e9)
    return {"eval_frames": frames, "env_workers": workers, "render_ms_per_frame": round(ms, 2),
            "eval_s": round(sec["eval"], 1), "eval_floor_s": round(eval_floor, 1),
            "eval_over_floor": round(sec["eval"] / eval_floor, 2) if eval_floor else None,
            "bc_gflop": round(flops / 1e9, 2), "bc_threads": threads, "matmul_gflops": round(gflops, 2),
            "train_s": round(sec["train"], 1), "bc_floor_s": round(bc_floor, 1),
            "bc_over_floor": round(sec["train"] / bc_floor, 2) if bc_floor else None,
            "load": [round(load0, 2), round(_load(), 2)]}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--ref", default="62858b0", help="reference commit (checked out as a git worktree under --work)")
    p.add_argument("--ref-repo", help="an existing checkout of the reference instead")
    p.add_argument("--this-repo", default=str(ROOT), help="the tree compared (default: this checkout; a snapshot "
                   "worktree keeps edits made while the bench runs out of it)")
    p.add_argument("--work", default="/tmp/scr_ft_probe_speed", help="model, reference worktree and probe outputs")
    p.add_argument("--reps", type=int, default=1, help="repetitions of the pair")
    p.add_argument("--quick", action="store_true", help=f"add {' '.join(QUICK)}")
    p.add_argument("--no-ref", action="store_true", help="run this tree alone (its floors, no comparison)")
    args = p.parse_args()
    work = Path(args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    trees = {"this": Path(args.this_repo).resolve()}
    if not args.no_ref:
        trees["reference"] = _ref_checkout(args)
    model = _model(work)
    extra = QUICK if args.quick else []
    runs: dict[str, list[dict]] = {name: [] for name in trees}
    for rep in range(args.reps):
        order = [n for n in (("reference", "this") if rep % 2 == 0 else ("this", "reference")) if n in trees]
        for name in order:
            out = work / f"{name}-{rep}"
            if out.exists():
                subprocess.run(["rm", "-rf", str(out)], check=True)
            r = run_once(trees[name], model, out, extra)
            runs[name].append(r)
            print(f"{name} rep {rep}: wall {r['wall_s']} s, cpu {r['cpu_s']} s, load {r['load_before']} -> "
                  f"{r['load_after']}; {r['seconds']}", flush=True)

    floor = floors(work / "this-0", model, trees["this"])
    print(f"\nthis tree, run 0: evaluation rendered {floor['eval_frames']} frames with {floor['env_workers']} "
          f"worker(s); {floor['render_ms_per_frame']} ms a frame side by side -> render floor "
          f"{floor['eval_floor_s']} s; evaluation {floor['eval_s']} s = {floor['eval_over_floor']}x its floor")
    print(f"BC: {floor['bc_gflop']} GFLOP (matmuls + convolutions) at {floor['matmul_gflops']} GFLOP/s "
          f"({floor['bc_threads']} thread(s)) -> arithmetic floor {floor['bc_floor_s']} s; BC {floor['train_s']} s "
          f"= {floor['bc_over_floor']}x its floor (load {floor['load'][0]} -> {floor['load'][1]})")
    doc = {"command": FIXED + extra, "runs": runs, "floors": floor, "cores": len(os.sched_getaffinity(0))}
    if "reference" in trees:
        compare(runs, args, doc)
    (work / "probe_speed.json").write_text(json.dumps(doc, indent=1))
    print(f"\nwritten {work / 'probe_speed.json'}")


def compare(runs: dict, args, doc: dict) -> None:
    """Per stage the median ratio reference / this tree, and the success per seed of both."""
    def med(name, key):
        vals = [r["seconds"][key] if key in STAGES else r[key] for r in runs[name]]
        return statistics.median(vals)

    print(f"\n{'stage':10s} {'reference s':>12s} {'this s':>8s} {'ratio':>7s}")
    ratios = {}
    for key in (*STAGES, "wall_s", "cpu_s"):
        a, b = med("reference", key), med("this", key)
        ratios[key] = round(a / b, 2) if b else None
        print(f"{key:10s} {a:12.1f} {b:8.1f} {ratios[key] if ratios[key] is not None else '-':>7}")
    print("\nsuccess per seed (reference | this), first repetition:")
    ref_s, this_s = runs["reference"][0]["success"], runs["this"][0]["success"]
    for enc in ref_s:
        seeds = sorted(ref_s[enc], key=int)
        print(f"  {enc:8s} " + "  ".join(f"seed {s}: {ref_s[enc][s]:.2f} | {this_s.get(enc, {}).get(s, float('nan')):.2f}"
                                         for s in seeds))
    doc.update(ref=args.ref_repo or args.ref, ratios=ratios)


if __name__ == "__main__":
    main()
