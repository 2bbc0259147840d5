"""`scr-ft probe` and `scr-ft probe-demos`. Heavy imports stay inside the commands."""

from __future__ import annotations

import argparse
import warnings
from typing import TYPE_CHECKING

from ..config.parse import add_overrides_arg
from ..errors import EXIT_INTERNAL, fail, run_command

if TYPE_CHECKING:
    from ..probe.config import ProbeConfig

ENCODER_HELP = ("comma list of encoder kinds run on MODEL: scr (SCREncoder, presets from scr_encoder.json), "
                "sd-vae (VAE latent baseline), random (random-init floor), state (privileged object state, the "
                "ceiling), pixels (the image average-pooled to 8x8x3, the floor), blind (proprioception only); "
                "state, pixels and blind need no MODEL")


def _csv(text: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip())


def _reported(func):
    """A bad option or a missing demos folder is one line on stderr and exit code 2, not a traceback
    (the probe's option checks raise ValueError); other errors as every command's (`run_command`)."""
    def run(args: argparse.Namespace) -> int:
        try:
            return run_command(func, args)
        except ValueError as e:
            return fail(e)

    return run


def _file_and_overrides(args: argparse.Namespace) -> tuple[dict, str]:
    """ProbeConfig fields from --config and KEY=VALUE words, and where they came from (for errors)."""
    from ..config.parse import load_config_file, with_overrides

    # `scr-ft probe epochs=2 --encoder state`: no MODEL given; MODEL words and overrides share the line
    words = [*_models(args), *args.overrides]
    args.overrides = [w for w in words if _is_override(w)]
    args.models = [w for w in words if not _is_override(w)]
    args.model = args.models[0] if args.models else ""  # the first MODEL, for what reads one
    source = args.config or "probe overrides"
    return with_overrides(load_config_file(args.config) if args.config else {}, args.overrides, source), source


def _is_override(word: str) -> bool:
    from ..config.parse import split_overrides

    return bool(split_overrides([word])[0])


def probe_config_from_args(args: argparse.Namespace) -> ProbeConfig:
    """The ProbeConfig of `scr-ft probe`: the suite's protocol < --config < KEY=VALUE < flags.

    Raises:
        ConfigError: bad keys or values (each named with the file); ValueError: contradicting flags.
    """
    from ..probe.config import ProbeConfig
    from ..probe.envs.suites import DEFAULT_SUITE

    overrides, source = _file_and_overrides(args)
    given = ProbeConfig.given(args)
    suite = given.pop("suite", None) or overrides.pop("suite", None) or DEFAULT_SUITE
    if args.lr is not None:
        warnings.warn("--lr is deprecated, use --learning-rate", FutureWarning, stacklevel=2)
        given.setdefault("learning_rate", args.lr)
    if "learning_rate" in given:
        overrides.pop("lr", None)  # the file's old spelling must not contradict the flag
    overrides.update(given)
    if args.quick and args.protocol not in (None, "quick"):
        raise ValueError(f"--quick and --protocol {args.protocol} contradict each other; give one")
    return ProbeConfig.for_suite(suite, quick=args.quick, protocol=args.protocol, source=source, **overrides)


def _models(args: argparse.Namespace) -> list[str]:
    """Every MODEL given (`args.models` once the words are sorted from the overrides)."""
    if getattr(args, "models", None) is not None:
        return list(args.models)
    return [args.model] if isinstance(args.model, str) and args.model else list(args.model or [])


def _short(path: str) -> str:
    """A model's label: its folder name; a checkpoint's U-Net (runs/x/checkpoint-500/unet_ema): checkpoint-500/unet_ema."""
    p = [x for x in path.rstrip("/").split("/") if x]
    if len(p) > 1 and p[-1].startswith("unet"):
        return f"{p[-2]}/{p[-1]}"
    return p[-1] if p else path


def encoder_specs(kinds: tuple[str, ...], models: list[str], unets: list[str], preset: str | None = None,
                  name: str | None = None) -> list:
    """The encoders of one `scr-ft probe` call: `scr` on every MODEL (and on every --unet, a checkpoint's
    U-Net on the first MODEL), `sd-vae` and `random` on every MODEL, the model-free kinds once.
    One model and one U-Net: labels are the kinds (or --name); more: KIND@FOLDER."""
    from ..probe.features import MODEL_FREE, EncoderSpec

    models = models or [""]
    variants: dict[str, list[tuple[str, str | None]]] = {}
    for k in kinds:
        if k in MODEL_FREE:
            variants[k] = [("", None)]
        elif k == "scr" and unets:
            variants[k] = [(models[0], u) for u in unets] + [(m, None) for m in models[1:]]
        else:
            variants[k] = [(m, None) for m in models]
    several = any(len(v) > 1 for v in variants.values())
    specs = []
    for k, items in variants.items():
        for model, unet in items:
            label = f"{k}@{_short(unet or model)}" if several and k not in MODEL_FREE else k
            if not several and len(kinds) == 1 and name:
                label = name
            specs.append(EncoderSpec(kind=k, path=model, preset=preset, unet=unet, name=label))
    return specs


def cmd_probe(args: argparse.Namespace) -> int:
    from ..probe.envs.suites import get_suite
    from ..probe.report import results_markdown

    cfg = probe_config_from_args(args)
    get_suite(cfg.suite).require_sim()  # after the config is checked: its errors need no simulator
    if args.policy:
        return _probe_policy(args, cfg)
    kinds = _csv(args.encoder)
    specs = encoder_specs(kinds, _models(args), args.unet or [], args.preset, args.name)
    cfg = cfg.resolve()
    print(f"probe: {', '.join(s.label for s in specs)} on {', '.join(_models(args)) or '-'} -> {cfg.out} "
          f"({len(cfg.tasks)} task(s) x {len(cfg.cameras)} camera(s) x {len(cfg.seeds)} seed(s), "
          f"{cfg.demos_per_task} demos/task, {cfg.epochs} epochs, device {cfg.device})")
    result = _run_units(args, specs, cfg)
    if result is None:
        return 0
    if result.resumed:
        print(f"resumed: {result.resumed['units']} finished unit(s) kept from {cfg.out}/units")
    print(results_markdown(result))
    print("seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in result.seconds.items()))
    print(f"outputs: {cfg.out}/results.json, results.csv, results.png, results.md, videos/")
    return 0


def _run_units(args: argparse.Namespace, specs: list, cfg: ProbeConfig):
    """The probe in this process (no --executor), on an executor, planned (--plan) or merged (--merge);
    None where no results.json is written (a plan, a SLURM array task)."""
    from ..probe.run import plan_units, run_probe

    given = [flag for flag, on in (("--plan", args.plan), ("--merge", args.merge),
                                   (f"--executor {args.executor}", args.executor)) if on]
    if len(given) > 1:
        raise ValueError(f"{' and '.join(given)}: give one")
    if args.plan:
        from ..probe.run import ensure_demos

        plan = plan_units(specs, cfg)
        ensure_demos(cfg)  # written once, before any array task starts
        for u in plan:
            print(f"  unit {u.index}: {u.encoder} {u.task} seeds {list(u.seeds)}")
        print(f"units: {len(plan)} (SLURM: sbatch --array=0-{len(plan) - 1} jobs/slurm/probe.sbatch ...)")
        return None
    if args.merge:
        from ..probe.units import merge_units

        return merge_units(specs, cfg)
    if args.executor:
        from ..executors import make_executor
        from ..probe.units import probe_on_executor

        executor = make_executor(args.executor, workers=args.workers, ray_address=args.ray_address,
                                 per_index=True)
        return probe_on_executor(executor, specs, cfg, resume=args.resume)
    return run_probe(specs, cfg, resume=args.resume)


def _probe_policy(args: argparse.Namespace, cfg: ProbeConfig) -> int:
    """`scr-ft probe --policy CHECKPOINT`: a trained LeRobot policy on the probe's episodes (no BC)."""
    from ..probe.policy_eval import LeRobotActor, evaluate_actor
    from ..probe.report import results_markdown

    if args.model:
        raise ValueError(f"--policy {args.policy}: the policy brings its own encoder; drop MODEL ({args.model})")
    try:
        import lerobot  # noqa: F401
    except ImportError as e:
        raise ValueError("--policy needs lerobot: run it in the lerobot env (scripts/setup_lerobot_env.sh)") from e
    cfg = cfg.resolve()
    actor = LeRobotActor(args.policy, device=cfg.device)
    label = args.name or f"lerobot-{actor.type}"
    print(f"probe: LeRobot policy {args.policy} ({actor.type}, camera {actor.camera}) -> {cfg.out} "
          f"({len(cfg.tasks)} task(s) x {cfg.eval_episodes} episodes, horizon {cfg.horizon})")
    result = evaluate_actor(actor, cfg, label, actor.identity())
    print(results_markdown(result))
    print(f"outputs: {cfg.out}/results.json, results.csv, results.png, results.md")
    return 0


def demos_per_task(args: argparse.Namespace) -> int | None:
    """--demos-per-task, or the old --per-task (with a warning); None when neither is given."""
    if args.old_per_task is not None:
        warnings.warn("--per-task is deprecated, use --demos-per-task", FutureWarning, stacklevel=2)
        return args.old_per_task
    return getattr(args, "per_task", None)


def cmd_probe_demos(args: argparse.Namespace) -> int:
    from ..probe.envs.demos import DemoConfig, write_demos
    from ..probe.envs.suites import get_suite

    given = DemoConfig.given(args)
    if demos_per_task(args) is not None:
        given["per_task"] = demos_per_task(args)
    cfg = DemoConfig(**given)
    demos_dir = args.demos_dir or args.out
    if args.format == "lerobot":  # checked before anything is rendered
        from ..probe.envs.lerobot_format import check_target, require_lerobot

        require_lerobot()
        check_target(args.out)
        demos_dir = args.demos_dir or f"{args.out.rstrip('/')}_demos"
    elif args.demos_dir or args.repo_id:
        raise ValueError("--demos-dir and --repo-id go with --format lerobot")
    get_suite(cfg.suite).require_sim()
    cfg = cfg.resolve()
    summary = write_demos(demos_dir, cfg, progress=not args.quiet)
    print(f"demos: {demos_dir} ({', '.join(cfg.cameras) or 'no cameras'}, {cfg.image_size} px)")
    ok = True
    for task, t in summary["tasks"].items():
        if task in cfg.tasks:
            print(f"  {task:20s} {t['episodes']:4d} kept  expert success {100 * t['expert_success_rate']:.1f}% "
                  f"({t['tried']} tried)  steps {min(t['steps'], default=0)}-{max(t['steps'], default=0)}")
            ok &= t["episodes"] >= cfg.per_task
    if not ok:  # the scripted experts failed, not the input
        return fail("some tasks have fewer demos than --demos-per-task (see the failed seeds in demos.json)",
                    EXIT_INTERNAL)
    if args.format == "lerobot":
        from ..probe.envs.lerobot_format import write_lerobot

        facts = write_lerobot(demos_dir, args.out, args.repo_id, progress=not args.quiet)
        print(f"lerobot: {args.out} (v3.0, {facts['episodes']} episodes, {facts['frames']} frames, {facts['fps']} fps, "
              f"{facts['seconds']:.1f} s): lerobot-train --dataset.repo_id={facts['repo_id']} --dataset.root={args.out}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from ..probe.envs.kitchen import require_sim
    from .reproduce import MiniConfig, reproduce_mini

    if not args.mini:
        raise ValueError("only the miniature reproduction exists on a CPU: scr-ft reproduce --mini OUT")
    require_sim()
    given = MiniConfig.given(args)
    cfg = MiniConfig.quick(**given) if args.quick else MiniConfig(**given)
    if args.tasks:
        cfg.probe_overrides = {**cfg.probe_overrides, "tasks": args.tasks}
    reproduce_mini(args.out, cfg, progress=not args.quiet)
    return 0


def _probe_help(defaults: ProbeConfig, mw: ProbeConfig):
    """--help text of a ProbeConfig flag: the field's help, then its default on each suite."""
    from ..probe.envs.suites import SUITES

    def shown(value) -> str:
        return ",".join(map(str, value)) if isinstance(value, tuple) else str(value)

    special = {
        "suite": "franka-kitchen (default) or metaworld; the protocol defaults below follow the suite",
        "out": "(default probes/<suite>, quick: probes/<suite>-quick)",
        "seeds": f"number of training seeds 0..N-1, default {len(defaults.seeds)} (a --config file or "
                 "seeds=[...] lists them)",
        "cameras": f"comma list, default {shown(defaults.cameras)} (metaworld: {shown(mw.cameras)}; also "
                   f"{','.join(SUITES['metaworld'].cameras[1:])})",
    }

    def help_of(f, text: str) -> str:
        if f.name in ("suite", "seeds"):
            return special[f.name]
        if f.name in special:
            return f"{text} {special[f.name]}" if f.name == "out" else special[f.name]
        ours, theirs = shown(getattr(defaults, f.name)), shown(getattr(mw, f.name))
        if not ours:
            return text
        return f"{text} (default {ours}" + (f", metaworld {theirs})" if theirs != ours else ")")

    return help_of


def register(subparsers) -> None:
    """Add `probe`, `probe-demos`, `reproduce` and `compare` to scr-ft's subcommands."""
    from ..probe.config import ProbeConfig
    from ..probe.envs.demos import DemoConfig
    from .reproduce import MiniConfig

    defaults = ProbeConfig()
    mw = ProbeConfig.for_suite("metaworld")
    p = subparsers.add_parser(
        "probe", help="encoder probe (Franka-Kitchen, Meta-World): BC on frozen features, success rates",
        description="Judge an encoder by behaviour cloning on its frozen features in MuJoCo: the Franka Kitchen "
                    "or Meta-World (offline: scripted demos, rendered on CPU or GPU). Needs scr-ft[probe]. Defaults "
                    "are each suite's published protocol (hours on a GPU); --quick is a minutes-long CPU check.")
    p.add_argument("model", nargs="*", default=[], help="scr-ft exports, diffusers SD folders or hub ids, one or "
                                                        "more (not needed for --encoder state)")
    p.add_argument("--config", help="YAML (or JSON) file of ProbeConfig fields, applied over the suite's "
                                    "protocol; KEY=VALUE overrides and flags take precedence over it")
    add_overrides_arg(p, "probe config", "epochs=50 tasks=[light_on]")
    p.add_argument("--encoder", default="scr", help=ENCODER_HELP)
    p.add_argument("--preset", help="SCREncoder preset (default: the one the export was made with, else the suite's, "
                                      "franka_kitchen / metaworld)")
    p.add_argument("--unet", nargs="+", help="U-Net folders replacing MODEL's unet/ (training checkpoints, e.g. "
                                             "runs/x/checkpoint-*/unet_ema): each is one more scr encoder")
    p.add_argument("--name", help="label of the encoder in tables (one encoder)")
    p.add_argument("--policy", metavar="CHECKPOINT",
                   help="evaluate a trained LeRobot policy (its pretrained_model folder) on the probe's episodes, "
                        "seeds and horizon instead of training BC; needs the lerobot env (docs/integrations.md)")
    p.add_argument("--protocol", choices=["full", "small", "quick"],
                   help="full: the suite's published protocol (default; hours on a GPU); small: the Franka-Kitchen "
                        "CPU protocol (knob_on in the moving kitchen, 64 px, 3 seeds x 20 episodes; docs/probes.md: what it "
                        "can and cannot tell apart); "
                        "quick: the smoke test")
    p.add_argument("--quick", action="store_true", help="= --protocol quick: 1 task, 1 camera, 4 demos, 40 epochs, 4 evaluation episodes, 128 px (minutes on a CPU)")
    ProbeConfig.add_arguments(p, help_of=_probe_help(defaults, mw))
    p.add_argument("--lr", type=float, help=argparse.SUPPRESS)  # the old name of --learning-rate
    p.add_argument("--resume", action="store_true", help="keep what a killed probe into the same --out finished: "
                   "each encoder x task x chunk of --seed-chunk seeds whose settings, weights and demos are unchanged")
    p.add_argument("--executor", choices=["local", "ray", "slurm"],
                   help="run each unit (encoder x task x seed chunk) as a task, then merge the units as --resume "
                        "does: local worker processes, ray (one task per unit; a GPU each where there are GPUs), "
                        "slurm (this array task's unit, SLURM_ARRAY_TASK_ID; see jobs/slurm/probe.sbatch)")
    p.add_argument("--workers", type=int, default=1, help="--executor local: units at a time (each with its "
                   "--env-workers processes); ray: CPUs of a local cluster")
    p.add_argument("--ray-address", help="Ray cluster to join (default: start a local one with --workers CPUs)")
    p.add_argument("--plan", action="store_true", help="print the units and their number (the SLURM array size), "
                                                       "write the demos, run nothing")
    p.add_argument("--merge", action="store_true", help="write results.json & co. from the finished units alone; "
                                                        "exit 2 naming the unfinished ones (their array indices)")
    p.set_defaults(func=_reported(cmd_probe))

    p = subparsers.add_parser("probe-demos", help="write scripted demos of a probe suite (Parquet + JPEG)",
                              description="Run the scripted experts (scr-ft's IK experts for Franka-Kitchen, "
                                          "metaworld's own policies for Meta-World) on randomised episodes and keep "
                                          "the successful ones, with per-camera frames. Needs scr-ft[probe].")
    p.add_argument("--out", required=True, help="demos folder (--format lerobot: the LeRobot dataset's root)")
    p.add_argument("--format", choices=["demos", "lerobot"], default="demos",
                   help="demos: scr-ft's demos folder (Parquet + JPEG, what scr-ft probe reads); lerobot: also a "
                        "LeRobot v3.0 dataset at --out, written by lerobot (run it with the lerobot env's scr-ft, "
                        "scripts/setup_lerobot_env.sh)")
    p.add_argument("--demos-dir", help="--format lerobot: the demos folder it is made from, kept (default "
                                       "<out>_demos; resumed when there, scr-ft probe demos_dir=... trains on it)")
    p.add_argument("--repo-id", help="--format lerobot: the dataset's repo id (default local/<out's name>; "
                                     "nothing is pushed)")
    DemoConfig.add_arguments(p)
    p.add_argument("--per-task", type=int, dest="old_per_task", help=argparse.SUPPRESS)  # --demos-per-task's old name
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_reported(cmd_probe_demos))

    p = subparsers.add_parser(
        "reproduce", help="miniature SCR-FT: base vs the same model fine-tuned on robot frames, probed paired",
        description="The SCR-FT comparison in one command on a CPU (docs/miniature.md): the tiny model trained on "
                    "procedural broad images (base), base fine-tuned on kitchen frames of other tasks and cameras "
                    "than the probe's (fine-tuned), base trained as long on more broad images (control); a gate on "
                    "held-out loss vs the content-free floor; then --protocol small probes base, fine-tuned, "
                    "control, random, pixels, blind and state on the same episodes. The result is the paired "
                    "difference fine-tuned - base with its s.e. Writes OUT/results.json/.csv/.md/.png, "
                    "loss_<arm>.png, gate.json. Needs scr-ft[probe].")
    p.add_argument("out", help="output folder")
    p.add_argument("--mini", action="store_true", help="the CPU-sized reproduction (the only one so far)")
    p.add_argument("--quick", action="store_true", help="minutes, not hours: too little power for the "
                                                        "paper's effect; the gate is reported, not enforced")
    MiniConfig.add_arguments(p)
    p.add_argument("--tasks", type=_csv, help="probe tasks, comma list (default: the small protocol's, knob_on)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_reported(cmd_reproduce))

    p = subparsers.add_parser("compare", help="one table and chart over probe results.json files, with paired "
                                              "differences", description=COMPARE_DESCRIPTION)
    p.set_defaults(func=_reported(cmd_compare))
    p.add_argument("results", nargs="+", help="results.json files (or folders holding one)")
    p.add_argument("--baseline", help="label of the entry the others are compared with (default: the first)")
    p.add_argument("--out", help="also write compare.json, compare.md and compare.png here")


COMPARE_DESCRIPTION = ("Rank encoders and checkpoints from any number of probe results.json (scr-ft probe, reproduce "
                       "--mini): success mean +- s.e. over BC seeds, and each one's difference from the baseline, "
                       "paired over BC seeds where the evaluation episodes match (docs/miniature.md).")


def cmd_compare(args: argparse.Namespace) -> int:
    from ..probe.compare import compare, compare_markdown, write_compare

    doc = compare(args.results, args.baseline)
    print(compare_markdown(doc), end="")
    if args.out:
        paths = write_compare(doc, args.out)
        print(f"wrote {', '.join(paths.values())}")
    return 0
