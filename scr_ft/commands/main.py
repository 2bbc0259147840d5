"""`scr-ft <command>`: a thin layer over importable functions, one subcommand per stage."""

from __future__ import annotations

import argparse
import os
import sys
import warnings

from .. import __version__
from ..errors import EXIT_BAD_INPUT, run_command


def _add_recipe_args(p: argparse.ArgumentParser) -> None:
    from ..config.parse import add_overrides_arg

    p.add_argument("recipe", help="recipe YAML (see data_recipes/)")
    add_overrides_arg(p, "recipe", "seed=3 sources.0.max_clips=100")


def cmd_build_dataset(args: argparse.Namespace) -> int:
    from ..config import load_recipe
    from ..executors import make_executor
    from ..pipeline.build import build_dataset, format_summary

    recipe = load_recipe(args.recipe, args.overrides)
    out = args.out or f"manifests/{recipe.name}"
    executor = make_executor(args.executor, workers=args.workers, ray_address=args.ray_address,
                             job_index=args.shard_index, num_jobs=args.num_shards)
    summary = build_dataset(recipe, out, executor, resume=args.resume, overwrite=args.overwrite,
                            retry_failed=args.retry_failed, progress=not args.quiet)
    if summary is not None:
        print(format_summary(summary))
        print(f"manifest: {out}  (scr-ft inspect {out})")
    return 0


def cmd_merge_manifests(args: argparse.Namespace) -> int:
    from ..pipeline.build import format_summary, merge_manifests

    summary = merge_manifests(args.manifest)
    print(format_summary(summary))
    print(f"manifest: {args.manifest}  (every shard present, complete, and matching its checksum)")
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from ..inspect import inspect_manifest

    report = inspect_manifest(args.manifest, out_dir=args.out, samples=args.samples, seed=args.seed,
                              verify=args.verify, rejected=args.rejected)
    print(report.text)
    return EXIT_BAD_INPUT if report.problems else 0  # a damaged manifest is bad input, as everywhere


def cmd_make_sample_data(args: argparse.Namespace) -> int:
    from ..sample_data import make_sample_data

    roots = make_sample_data(args.out)
    for source, path in roots.items():
        print(f"{source}: {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from .demo import DEMO_RECIPE, cmd_demo

    parser = argparse.ArgumentParser(
        prog="scr-ft",
        description="Fine-tune Stable Diffusion into a visual representation for robot control (SCR-FT). "
                    "Start with `scr-ft demo`; `scr-ft COMMAND --help` explains each stage.",
    )
    parser.add_argument("--version", action="version", version=f"scr-ft {__version__}")
    parser.add_argument("--verbose", action="store_true",
                        help="keep the warnings and per-file progress bars of diffusers/transformers/hub")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("build-dataset", help="sample clips into sharded Parquet manifests",
                       description="Sample frames from the middle third of each clip of the recipe's sources, "
                                   "caption them with the embodiment prefix, and write sharded Parquet.")
    _add_recipe_args(p)
    p.add_argument("--out", help="manifest folder or filesystem URI, e.g. s3://bucket/m (default: manifests/<name>)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (0: inline, no per-clip timeout)")
    p.add_argument("--resume", action="store_true", help="finish a killed build: complete shards are kept")
    p.add_argument("--retry-failed", action="store_true", help="redo the shards that recorded failed clips")
    p.add_argument("--overwrite", action="store_true", help="delete an existing build in --out first")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--executor", choices=["local", "ray", "slurm"], default="local",
                   help="local worker processes; ray: one Ray task per shard; slurm: this array task's slice "
                        "(from SLURM_ARRAY_TASK_ID/COUNT), summary by merge-manifests")
    p.add_argument("--ray-address", help="Ray cluster to join (default: start a local one with --workers CPUs)")
    p.add_argument("--shard-index", type=int, help="build only shards j with j %% NUM_SHARDS == SHARD_INDEX")
    p.add_argument("--num-shards", type=int, help="how many jobs share the build (see --shard-index)")
    p.set_defaults(func=cmd_build_dataset)

    p = sub.add_parser("merge-manifests", help="check every shard of a sliced build and write manifest.json")
    p.add_argument("manifest", help="manifest folder (local path or filesystem URI)")
    p.set_defaults(func=cmd_merge_manifests)

    p = sub.add_parser("inspect", help="counts, caption lengths and a contact sheet of a manifest")
    p.add_argument("manifest", help="manifest folder")
    p.add_argument("--out", help="where the PNGs go (default: <manifest>/inspect)")
    p.add_argument("--samples", type=int, default=24, help="images on the contact sheet")
    p.add_argument("--seed", type=int, default=0, help="which random samples")
    p.add_argument("--verify", action="store_true", help="also check every shard's sha256")
    p.add_argument("--rejected", action="store_true",
                   help="also draw rejected.png: frames the recipe's filters rejected, per filter, and "
                        "near-duplicate rows beside their originals (tune thresholds by looking)")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("make-sample-data", help="write small clips in the three datasets' real layouts")
    p.add_argument("out", nargs="?", default="sample_data", help="folder (default: sample_data)")
    p.set_defaults(func=cmd_make_sample_data)

    p = sub.add_parser("demo", help="run every stage on generated sample data (minutes on a CPU)")
    p.add_argument("--out", default="demo", help="folder for everything the demo writes (default: demo)")
    p.add_argument("--recipe", default=DEMO_RECIPE, help="data recipe (default: the packaged demo.yaml, data_recipes/demo.yaml in the repo)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--steps", type=int, default=20, help="training steps on the tiny model")
    p.add_argument("--data-only", action="store_true", help="stop after the data stage")
    p.set_defaults(func=cmd_demo)

    from .export import register as register_export  # export, attention
    from .probe import register as register_probe  # probe, probe-demos
    from .train import register as register_train  # train, cache-latents, tiny-model

    register_train(sub)
    register_export(sub)
    register_probe(sub)
    return parser


def _quiet_third_party() -> None:
    """Keep scr-ft's own output readable: the libraries read these before their first import."""
    for name, value in (("TRANSFORMERS_VERBOSITY", "error"), ("DIFFUSERS_VERBOSITY", "error"),
                        ("HF_HUB_DISABLE_PROGRESS_BARS", "1"), ("TRANSFORMERS_NO_ADVISORY_WARNINGS", "1")):
        os.environ.setdefault(name, value)


def main(argv: list[str] | None = None) -> int:
    from ..config.parse import parse_args

    args = parse_args(build_parser(), argv)
    if not args.verbose:
        _quiet_third_party()
        # a deprecated key or flag is one line ("warning: ... write learning_rate"), not a source excerpt
        warnings.formatwarning = lambda message, category, *_, **__: f"warning: {message}\n"
    try:
        from ..settings import check_environment

        # SCR_FT_* settings: one error naming the variable before anything is read or written
        return run_command(lambda a: (check_environment(), a.func(a))[1], args)
    except KeyboardInterrupt:
        print("interrupted: complete shards are kept; rerun with --resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
