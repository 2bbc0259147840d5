"""`scr-ft probe` and `scr-ft probe-demos`. Heavy imports stay inside the commands."""

from __future__ import annotations

import argparse
import dataclasses
import sys

ENCODER_HELP = ("comma list of encoder kinds run on MODEL: scr (SCREncoder, presets from scr_encoder.json), "
                "sd-vae (VAE latent baseline), random (random-init floor), state (privileged object state)")


def _csv(text: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip())


def _reported(func):
    """A bad option or a missing demos folder is one line on stderr and exit code 2, not a traceback."""
    def run(args: argparse.Namespace) -> int:
        try:
            return func(args)
        except (ValueError, FileNotFoundError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2

    return run


def cmd_probe(args: argparse.Namespace) -> int:
    from .config import ProbeConfig
    from .features import EncoderSpec
    from .report import results_markdown
    from .run import run_probe
    from .suites import get_suite

    get_suite(args.suite).require_sim()
    overrides = {}
    for name in ("out", "demos_dir", "cache_dir", "device", "dtype"):
        if getattr(args, name):
            overrides[name] = getattr(args, name)
    for name in ("epochs", "eval_every", "eval_episodes", "horizon", "image_size", "parallel_envs", "batch_size",
                 "cpu_threads"):
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    if args.lr is not None:
        overrides["lr"] = args.lr
    if args.demos_per_task is not None:
        overrides["demos_per_task"] = args.demos_per_task
    if args.tasks:
        overrides["tasks"] = _csv(args.tasks)
    if args.cameras:
        overrides["cameras"] = _csv(args.cameras)
    if args.seeds is not None:
        overrides["seeds"] = tuple(range(args.seeds))
    cfg = ProbeConfig.for_suite(args.suite, quick=args.quick, **overrides)
    kinds = _csv(args.encoder)
    specs = [EncoderSpec(kind=k, path=args.model, preset=args.preset, unet=args.unet,
                         name=k if len(kinds) > 1 else (args.name or k)) for k in kinds]
    cfg = cfg.resolve()
    print(f"probe: {', '.join(kinds)} on {args.model} -> {cfg.out} ({len(cfg.tasks)} task(s) x "
          f"{len(cfg.cameras)} camera(s) x {len(cfg.seeds)} seed(s), {cfg.demos_per_task} demos/task, "
          f"{cfg.epochs} epochs, device {cfg.device})")
    result = run_probe(specs, cfg)
    print(results_markdown(result))
    print("seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in result.seconds.items()))
    print(f"outputs: {cfg.out}/results.json, results.csv, results.png, results.md, videos/")
    return 0


def cmd_probe_demos(args: argparse.Namespace) -> int:
    from .demos import DemoConfig, write_demos
    from .suites import get_suite

    get_suite(args.suite).require_sim()
    cfg = DemoConfig(suite=args.suite, per_task=args.per_task, image_size=args.image_size)
    if args.tasks:
        cfg.tasks = _csv(args.tasks)
    if args.cameras is not None:
        cfg.cameras = _csv(args.cameras)
    cfg = cfg.resolve()
    summary = write_demos(args.out, cfg, progress=not args.quiet)
    print(f"demos: {args.out} ({', '.join(cfg.cameras) or 'no cameras'}, {cfg.image_size} px)")
    ok = True
    for task, t in summary["tasks"].items():
        if task in cfg.tasks:
            print(f"  {task:20s} {t['episodes']:4d} kept  expert success {100 * t['expert_success_rate']:.1f}% "
                  f"({t['tried']} tried)  steps {min(t['steps'], default=0)}-{max(t['steps'], default=0)}")
            ok &= t["episodes"] >= cfg.per_task
    if not ok:
        print("error: some tasks have fewer demos than --per-task (see the failed seeds in demos.json)", file=sys.stderr)
    return 0 if ok else 1


def register(subparsers) -> None:
    """Add `probe` and `probe-demos` to scr-ft's subcommands."""
    from .config import ProbeConfig
    from .suites import SUITES

    defaults = ProbeConfig()
    mw = ProbeConfig.for_suite("metaworld")
    helps = {f.name: f.metadata.get("help", "") for f in dataclasses.fields(ProbeConfig)}
    suites = list(SUITES)
    p = subparsers.add_parser(
        "probe", help="encoder probe (Franka-Kitchen, Meta-World): BC on frozen features, success rates",
        description="Judge an encoder by behaviour cloning on its frozen features in MuJoCo: the Franka Kitchen "
                    "or Meta-World (offline: scripted demos, rendered on CPU or GPU). Needs scr-ft[probe]. Defaults "
                    "are each suite's published protocol (hours on a GPU); --quick is a minutes-long CPU check.")
    p.add_argument("model", nargs="?", default="", help="scr-ft export, diffusers SD folder or hub id "
                                                        "(not needed for --encoder state)")
    p.add_argument("--suite", default="franka-kitchen", choices=suites,
                   help="franka-kitchen (default) or metaworld; the protocol defaults below follow the suite")
    p.add_argument("--encoder", default="scr", help=ENCODER_HELP)
    p.add_argument("--preset", help="SCREncoder preset (default: the suite's, franka_kitchen / metaworld)")
    p.add_argument("--unet", help="U-Net folder replacing MODEL's unet/ (a training checkpoint)")
    p.add_argument("--name", help="label of the encoder in tables (one encoder)")
    p.add_argument("--quick", action="store_true", help="1 task, 1 camera, 4 demos, 40 epochs, 4 evaluation episodes, 128 px (minutes on a CPU)")
    p.add_argument("--out", help=f"{helps['out']} (default probes/<suite>, quick: probes/<suite>-quick)")
    p.add_argument("--demos-dir", help=helps["demos_dir"])
    p.add_argument("--cache-dir", help=helps["cache_dir"])
    p.add_argument("--tasks", help=f"comma list, default {','.join(defaults.tasks)} (metaworld: {','.join(mw.tasks)})")
    p.add_argument("--cameras", help=f"comma list, default {','.join(defaults.cameras)} (metaworld: "
                                     f"{','.join(mw.cameras)}; also {','.join(SUITES['metaworld'].cameras[1:])})")
    p.add_argument("--demos-per-task", type=int, help=f"default {defaults.demos_per_task}")
    p.add_argument("--seeds", type=int, help=f"number of training seeds, default {len(defaults.seeds)}")
    for name in ("epochs", "eval_every", "eval_episodes", "horizon", "image_size", "parallel_envs", "batch_size",
                 "cpu_threads"):
        p.add_argument("--" + name.replace("_", "-"), type=int,
                       help=f"{helps[name]} (default {getattr(defaults, name)}, metaworld {getattr(mw, name)})")
    p.add_argument("--lr", type=float, help=f"default {defaults.lr} (metaworld {mw.lr})")
    p.add_argument("--device", help=helps["device"])
    p.add_argument("--dtype", help=helps["dtype"])
    p.set_defaults(func=_reported(cmd_probe))

    p = subparsers.add_parser("probe-demos", help="write scripted demos of a probe suite (Parquet + JPEG)",
                              description="Run the scripted experts (scr-ft's IK experts for Franka-Kitchen, "
                                          "metaworld's own policies for Meta-World) on randomised episodes and keep "
                                          "the successful ones, with per-camera frames. Needs scr-ft[probe].")
    p.add_argument("--suite", default="franka-kitchen", choices=suites)
    p.add_argument("--out", required=True, help="demos folder")
    p.add_argument("--per-task", type=int, default=25, help="successful demos per task (default 25)")
    p.add_argument("--tasks", help="comma list (default: all five of the suite)")
    p.add_argument("--cameras", help="comma list (default left,right,top; metaworld: top_cap2; '' for none)")
    p.add_argument("--image-size", type=int, default=256)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_reported(cmd_probe_demos))
