"""`scr-ft reproduce --mini OUT`: the SCR-FT comparison, base vs the same model fine-tuned, on a 2-core CPU.

    1 data      broad procedural images (dead leaves, 1/f colour noise, stripes; templated captions)
                written as image folders; scripted Franka-Kitchen episodes of the tasks and cameras the
                probe does NOT use (the paper's "no task-specific data"), seeds from TRAIN_DEMO_SEED_BASE
    2 datasets  `build-dataset` on each: broad (base), more broad (control), robot (fine-tuned, captions
                "Robot hand <instruction>")
    3 train     base: the tiny model from random init on the broad images; fine-tuned: base + N steps on
                the robot frames; control: base + the same N steps on more broad images. Each run logs
                its held-out loss and content-free floor (train/heldout.py)
    4 gate      base's and fine-tuned's held-out loss must be below GATE_RATIO x their floor, or the
                command stops here (OUT/gate.json says by how much): an instrument that has not learnt
                the images cannot say anything about SCR-FT
    5 probe     `--protocol small` on base, fine-tuned, control, random (the tiny model itself), pixels,
                blind, state: the same demos and evaluation episodes for every arm. The compared arms
                (base, fine-tuned, control) get BC seeds a chunk at a time until the paired s.e. of
                fine-tuned - base is at most `target_se` (or `seeds` are spent); the references get
                `reference_seeds`. Each finished chunk is kept (probe units), so `--resume` goes on
                after a kill
The primary result is the paired difference fine-tuned - base over BC seeds (scr_ft/probe/compare.py);
docs/miniature.md states the decision rule and the smallest detectable effect.
Outputs under OUT: results.json (`summary`: label -> mean, se; `paired`; `gate`), results.csv,
results.md, results.png, loss_<arm>.png, gate.json and every stage's folder.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from ..config.parse import config_field as _f
from ..config.typed import TypedConfig
from ..errors import EXIT_BAD_INPUT
from ..fs import write_bytes_atomic, write_json_atomic
from ..train.run_layout import LOSS_PNG, METRICS_FILE, checkpoint_dir

TRAIN_DEMO_SEED_BASE = 500_000  # probe demos use 0.., evaluation 1_000_000..
LABELS = ("base", "fine-tuned", "control", "random", "pixels", "blind", "state")
PAIRED = (("fine-tuned", "base"), ("control", "base"))
DECISION_Z = 2.0  # docs/miniature.md, fixed before the first run: a direction is shown beyond 2 paired s.e.
GATE_RATIO = 0.9  # held-out loss must be at least 10 % below the content-free floor
CONTROL_IMAGE_OFFSET = 1_000_000  # the control's broad images: indices the base never saw
ARMS = ("base", "fine-tuned", "control")  # the compared arms; the other labels are references
MIN_CHUNKS = 2  # the s.e. rule is read from the second chunk on: one chunk's s.e. is itself too noisy


def verdict(paired: dict[str, float]) -> str:
    """The pre-registered reading of fine-tuned - base ({"mean", "se"}, success fractions)."""
    mean, se = paired["mean"], paired["se"]
    if se > 0 and mean > DECISION_Z * se:
        return "fine-tuning helps"
    if se > 0 and mean < -DECISION_Z * se:
        return "fine-tuning hurts"
    return "no difference detected"


ROBOT_FRAMES = 4  # frames per fine-tuning demo


class GateFailed(RuntimeError):
    """The base or fine-tuned model did not learn the images: nothing to probe."""

    exit_code = EXIT_BAD_INPUT


@dataclass
class MiniConfig(TypedConfig):
    config_name: ClassVar[str] = "reproduce config"

    broad_images: int = _f(3000, "procedural images the base trains on (the control trains on as many others)")
    image_size: int = _f(128, "training side: 16 x 16 latents, so every preset layer keeps a >= 2 x 2 map")
    base_steps: int = _f(400, "steps of the base from random init")
    finetune_steps: int = _f(100, "steps of fine-tuned and of control, each from the base")
    batch_size: int = _f(16, "training batch")
    learning_rate: float = _f(1e-3, "the base's learning rate (a random-init tiny U-Net: larger than SD's 1e-4)")
    finetune_learning_rate: float = _f(3e-4, "fine-tuned's and control's learning rate")
    validation_rows: int = _f(64, "held-out rows per training manifest (held-out loss and floor)")
    # robot frames without the probe's task and camera (the probe: knob_on, left)
    train_tasks: tuple[str, ...] = _f(("light_on", "slide_open", "hinge_open", "micro_open"),
                                      "fine-tuning demo tasks, comma list (never the probe's)")
    train_cameras: tuple[str, ...] = _f(("right", "top"), "fine-tuning cameras, comma list (never the probe's)")
    train_demos_per_task: int = _f(15, "fine-tuning demos per task (x cameras x 4 frames = robot manifest rows)",
                                   aliases=("--train-demos",))
    seeds: int = _f(24, "BC seeds of base, fine-tuned and control at most (x 20 evaluation episodes each)")
    seed_chunk: int = _f(6, "BC seeds probed together; the s.e. is read after each chunk, and a chunk is what "
                            "--resume keeps")
    target_se: float = _f(0.04, "stop adding seed chunks once the paired s.e. of fine-tuned - base is at most this "
                                "(success fraction; 0: probe all `seeds`)")
    reference_seeds: int = _f(6, "BC seeds of random, pixels, blind and state (they calibrate; they are not compared)")
    probe_overrides: dict[str, Any] = field(default_factory=dict, metadata={
        "help": "ProbeConfig fields over the small protocol (--tasks sets tasks)", "cli": False})
    gate: str = _f("enforce", "enforce: stop before the probe when the gate fails; report: record it and go on",
                   choices=("enforce", "report"))
    workers: int = _f(1, "build-dataset worker processes")
    resume: bool = _f(False, "keep OUT's finished training runs and probe chunks instead of computing them again")

    def problems(self) -> list[str]:
        p = [f"{name}: must be >= 1, got {getattr(self, name)}" for name in ("seeds", "seed_chunk", "reference_seeds")
             if getattr(self, name) < 1]
        if self.target_se < 0:
            p.append(f"target_se: must be >= 0 (0: all seeds), got {self.target_se}")
        # the fine-tuning manifest: 4 frames of each demo of each task and camera (_robot_recipe)
        robot_rows = len(self.train_tasks) * self.train_demos_per_task * len(self.train_cameras) * ROBOT_FRAMES
        for name, rows in (("robot", robot_rows), ("broad", self.broad_images)):
            if self.validation_rows >= rows:
                p.append(f"validation_rows: {self.validation_rows} held-out rows leave none of the {name} manifest's "
                         f"{rows} rows to train on")
        return p

    @classmethod
    def quick(cls, **overrides: Any) -> MiniConfig:
        """Minutes instead of hours: too few steps and seeds to detect the paper's effect; the
        gate is reported, not enforced. Its detection limit is printed with the results (2 x paired s.e.)."""
        base = {"broad_images": 192, "base_steps": 60, "finetune_steps": 20, "batch_size": 8,
                "train_tasks": ("light_on",), "train_demos_per_task": 2, "seeds": 2, "seed_chunk": 2,
                "target_se": 0.0, "reference_seeds": 2, "gate": "report",
                "validation_rows": 4,  # of the 16 robot rows (1 task x 2 demos x 2 cameras x 4 frames)
                "probe_overrides": {"demos_per_task": 4, "epochs": 10, "eval_every": 10, "eval_episodes": 4,
                                    "horizon": 60, "video_episodes": 0}}
        return cls(**{**base, **overrides})

    # --- every stage's config, derived here from this one (nothing below re-types a setting) ----------
    def probe_config(self, out: Path):
        """The probe: `--protocol small` with this run's seeds, chunks and overrides; an encoder whose model
        records no trained side (the random arm) is resized to the training side."""
        from ..probe.config import ProbeConfig

        return ProbeConfig.small(**{"out": str(out / "probe"), "seeds": tuple(range(self.seeds)),
                                    "seed_chunk": self.seed_chunk, "encoder_resolution": self.image_size,
                                    **self.probe_overrides})

    def demo_config(self, probe):
        """The fine-tuning demos: the probe's suite and moving kitchen, other tasks and cameras, their own
        seeds, rendered at the side the robot manifest stores (not the probe's: no upsampling)."""
        return probe.demo_config(tasks=tuple(self.train_tasks), cameras=tuple(self.train_cameras),
                                 per_task=self.train_demos_per_task, image_size=self.image_size,
                                 seed_base=TRAIN_DEMO_SEED_BASE)

    def recipe(self, name: str):
        """The recipe of manifest `name` (broad, broad_more: procedural images; robot: the fine-tuning
        demos), media relative to OUT, at the training side."""
        from ..config.recipe import BridgeConfig, DataRecipe, ProbeDemosConfig

        if name == "robot":  # kitchen frames of other tasks and cameras
            source = ProbeDemosConfig(kind="probe_demos", media=ROBOT_DEMOS, cameras=list(self.train_cameras),
                                      embodiment="Robot hand")
            return DataRecipe(name="mini_robot", sources=[source], seed=0, frames_per_clip=ROBOT_FRAMES,
                              window="middle_third", image_size=self.image_size, clips_per_shard=64)
        return DataRecipe(name=name, sources=[BridgeConfig(kind="bridge_v2", media=name)], seed=0,
                          frames_per_clip=1, image_size=self.image_size, clips_per_shard=256,
                          caption_template="{text}")

    def train_config(self, out: Path, arm: str, pretrained: Path, data: str, steps: int, lr: float):
        """One arm's training: its side is the manifest's (TrainConfig.resolution unset), the rest from here."""
        from ..train.config import TrainConfig

        return TrainConfig(data=str(out / "manifests" / data), output_dir=str(out / "runs" / arm),
                           pretrained=str(pretrained), cpu=True, max_steps=steps, batch_size=self.batch_size,
                           learning_rate=lr, checkpoint_every=steps, num_workers=0, report_to="none",
                           cache_latents=True, shuffle_buffer=256, log_every=max(1, steps // 50),
                           validation_rows=self.validation_rows, validation_every=max(1, steps // 5))


ROBOT_DEMOS = "train_demos"  # OUT/<this>: the fine-tuning demos the robot recipe reads


def reproduce_mini(out: str | Path, cfg: MiniConfig | None = None, progress: bool = True) -> dict[str, Any]:
    """Run the five stages into `out`; returns the results.json document.

    Raises:
        GateFailed: with `gate="enforce"`, the base's or fine-tuned model's held-out loss is not below
            GATE_RATIO x its content-free floor (OUT/gate.json holds the numbers).
    """
    from ..models import build_tiny_pipeline
    from ..probe.envs.demos import write_demos
    from ..probe.features import EncoderSpec
    from ..probe.report import results_markdown
    from ..probe.run import UNITS_DIR, run_probe, seed_chunks

    cfg = cfg or MiniConfig()
    cfg.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    probe_cfg = cfg.probe_config(out)
    leaked = sorted(set(cfg.train_tasks) & set(probe_cfg.tasks)) + sorted(set(cfg.train_cameras) & set(probe_cfg.cameras))
    if leaked:
        raise ValueError(f"fine-tuning data would hold the probe's own tasks/cameras {leaked}: the paper uses none")
    seconds: dict[str, float] = {}
    t_all = time.perf_counter()

    def stage(n: int, text: str) -> float:
        print(f"[{n}/5] {text}", flush=True)
        return time.perf_counter()

    t0 = stage(1, f"data -> {out / 'broad'}, {out / ROBOT_DEMOS}")
    write_broad_images(out / "broad", cfg.broad_images, cfg.image_size, start=0)
    write_broad_images(out / "broad_more", cfg.broad_images, cfg.image_size, start=CONTROL_IMAGE_OFFSET)
    write_demos(out / ROBOT_DEMOS, cfg.demo_config(probe_cfg), progress=progress)
    seconds["data"] = time.perf_counter() - t0

    t0 = stage(2, "build-dataset: broad, broad_more, robot")
    rows = {name: _build(out, name, cfg.recipe(name), cfg, progress) for name in ("broad", "broad_more", "robot")}
    seconds["datasets"] = time.perf_counter() - t0

    t0 = stage(3, f"train: base {cfg.base_steps} steps, fine-tuned and control {cfg.finetune_steps} steps each")
    if not (cfg.resume and (out / "tiny_model" / "model_index.json").is_file()):
        build_tiny_pipeline(out / "tiny_model", seed=0)
    runs = {"base": _train(out, "base", out / "tiny_model", "broad", cfg.base_steps, cfg.learning_rate, cfg)}
    for arm, data in (("fine-tuned", "robot"), ("control", "broad_more")):
        runs[arm] = _train(out, arm, out / "exports" / "base", data, cfg.finetune_steps, cfg.finetune_learning_rate, cfg)
    seconds["train"] = time.perf_counter() - t0

    gate = _gate(runs, cfg)
    write_json_atomic(out / "gate.json", gate)
    print(_gate_text(gate))
    if not gate["passed"] and cfg.gate == "enforce":
        raise GateFailed(f"{out / 'gate.json'}: {_gate_text(gate)}; nothing to probe (train longer: --base-steps)")

    target = f"paired s.e. <= {100 * cfg.target_se:g} points" if cfg.target_se else "every seed"
    t0 = stage(5, f"probe --protocol small: {', '.join(ARMS)} {cfg.seed_chunk} seeds at a time up to {cfg.seeds} "
                  f"({target}); references {cfg.reference_seeds} seeds -> {probe_cfg.out}")
    specs = [EncoderSpec("scr", str(out / "exports" / arm), name=arm) for arm in ARMS]
    specs += [EncoderSpec("scr", str(out / "tiny_model"), name="random"), EncoderSpec("pixels", name="pixels"),
              EncoderSpec("blind", name="blind"), EncoderSpec("state", name="state")]
    units = Path(probe_cfg.out) / UNITS_DIR
    if not cfg.resume:
        shutil.rmtree(units, ignore_errors=True)
    earlier = {u.name for u in units.glob("*.json")}  # units of an earlier (killed) run, kept by --resume
    reference_seeds = {label: tuple(range(cfg.reference_seeds)) for label in LABELS if label not in ARMS}
    chunks = seed_chunks(probe_cfg.seeds, cfg.seed_chunk)
    sequence = []  # the paired difference after each chunk: how the s.e. came down
    for k in range(1, len(chunks) + 1):
        seeds = tuple(s for c in chunks[:k] for s in c)
        result = run_probe(specs, dataclasses.replace(probe_cfg, seeds=seeds), progress=progress, resume=True,
                           seeds=reference_seeds)
        paired = _paired(Path(probe_cfg.out) / "results.json")
        ft = paired["fine-tuned-base"]
        sequence.append({"seeds": len(seeds), "mean": ft["mean"], "se": ft["se"]})
        print(f"after {len(seeds)} seeds: fine-tuned - base {100 * ft['mean']:+.1f} ± {100 * ft['se']:.1f} points",
              flush=True)
        if cfg.target_se and k >= MIN_CHUNKS and ft["se"] <= cfg.target_se:
            break
    seconds["probe"] = time.perf_counter() - t0
    seconds["total"] = time.perf_counter() - t_all

    probe_doc = result.to_dict()
    summ = {k: {"mean": probe_doc["summary"][k]["mean"], "se": probe_doc["summary"][k]["se"]} for k in LABELS}
    episodes = {k: len([r for r in probe_doc["runs"] if r["encoder"] == k]) * probe_cfg.eval_episodes for k in LABELS}
    doc = {"summary": summ, "paired": paired, "verdict": verdict(paired["fine-tuned-base"]), "gate": gate,
           "sequence": sequence, "episodes": episodes, "resumed": _earlier_units(earlier, result),
           "loss": {arm: r["loss"] for arm, r in runs.items()},
           "seconds": {k: round(v, 1) for k, v in seconds.items()}, "wall_seconds": round(seconds["total"], 1),
           "config": cfg.to_dict(), "probe_config": probe_doc["config"], "probe_seconds": probe_doc["seconds"],
           "manifest_rows": rows, "runs": probe_doc["runs"]}
    for name in ("csv", "png"):
        shutil.copyfile(out / "probe" / f"results.{name}", out / f"results.{name}")
    md = _markdown(doc) + "\n" + results_markdown(result)
    write_bytes_atomic(out / "results.md", md.encode())
    write_json_atomic(out / "results.json", doc)
    print(md)
    print(f"wall time {seconds['total'] / 60:.1f} min; outputs: {out}/results.json, results.csv, results.md, "
          f"results.png, loss_<arm>.png, gate.json")
    return doc


def _earlier_units(earlier: set[str], result) -> dict[str, Any]:
    """The probe units an earlier run finished that this one kept, and what they cost then."""
    costs = [c for name, c in result.resumed.get("kept", {}).items() if name in earlier]
    spent = round(sum(sum(c.values()) for c in costs), 1) if all(costs) else None  # None: not recorded
    return {"units": len(costs), "seconds": spent} if costs else {}


def _paired(results_json: Path) -> dict[str, dict[str, Any]]:
    """`PAIRED` differences ({"mean", "se", "paired"}) of a probe's results.json."""
    from ..probe.compare import difference, load_entries

    entries = {e.label: e for e in load_entries([results_json])}
    paired = {}
    for a, b in PAIRED:
        d = difference(entries[a], entries[b])
        paired[f"{a}-{b}"] = {"mean": d["diff"], "se": d["se"], "paired": d["paired"]}
    return paired


def write_broad_images(root: Path, count: int, side: int, start: int = 0) -> Path:
    """Procedural images as image folders with a caption beside each (the `bridge_v2` layout:
    <root>/procedural/traj<i>/images0/im_0.jpg + lang.txt), so build-dataset reads them like any data."""
    import cv2

    from ..media.procedural import procedural_image

    done = root / ".complete"
    if done.is_file() and done.read_text() == f"{count} {side} {start}":
        return root
    shutil.rmtree(root, ignore_errors=True)
    for i in range(start, start + count):
        folder = root / "procedural" / f"traj{i}" / "images0"  # bridge_v2 reads traj* folders
        folder.mkdir(parents=True)
        rgb, caption = procedural_image(i, side)
        cv2.imwrite(str(folder / "im_0.jpg"), rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        (folder.parent / "lang.txt").write_text(caption + "\n")
    done.write_text(f"{count} {side} {start}")
    return root


def _build(out: Path, name: str, recipe, cfg: MiniConfig, progress: bool) -> int | None:
    """Build one manifest from its recipe object: checked by the rules every recipe file meets
    (parse_recipe, paths relative to OUT), recorded in OUT/recipe_<name>.yaml, built into OUT/manifests/<name>."""
    import yaml

    from ..config.recipe import parse_recipe
    from ..pipeline.build import build_dataset, format_summary

    path = out / f"recipe_{name}.yaml"
    data = recipe.to_dict()
    checked = parse_recipe(data, str(path), out)
    write_bytes_atomic(path, (f"# written by scr-ft reproduce --mini: the {name} manifest's recipe\n"
                              + yaml.safe_dump(data, sort_keys=False)).encode())
    summary = build_dataset(checked, out / "manifests" / name, workers=cfg.workers, overwrite=True,
                            progress=progress)
    print(format_summary(summary))
    return summary.get("rows") if isinstance(summary, dict) else None


def _train(out: Path, arm: str, pretrained: Path, data: str, steps: int, lr: float, cfg: MiniConfig) -> dict[str, Any]:
    """Train one arm and export it to OUT/exports/<arm>; returns its held-out loss, floor and curve."""
    import torch

    from ..export.export import export_checkpoint
    from ..train.launch import run_train

    run = out / "runs" / arm
    last = checkpoint_dir(run, steps)
    reuse = cfg.resume and (last / "unet").is_dir() and (out / "exports" / arm / "model_index.json").is_file()
    if not reuse:
        shutil.rmtree(run, ignore_errors=True)
        tcfg = cfg.train_config(out, arm, pretrained, data, steps, lr)
        threads = torch.get_num_threads()
        try:
            if run_train(tcfg) != 0:
                raise RuntimeError(f"training {arm} failed; see {run}")
        finally:
            torch.set_num_threads(threads)
        export_checkpoint(run, out / "exports" / arm, overwrite=True)
    if (run / LOSS_PNG).is_file():
        shutil.copyfile(run / LOSS_PNG, out / f"loss_{arm}.png")
    return {"loss": _loss_summary(run / METRICS_FILE)}


def _loss_summary(metrics: Path) -> dict[str, Any]:
    rows = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()] if metrics.is_file() else []
    train = [(r["step"], r["loss"]) for r in rows if "loss" in r]
    held = [(r["step"], r["heldout_loss"], r["content_free_floor"]) for r in rows if "heldout_loss" in r]
    out: dict[str, Any] = {"curve": [{"step": s, "loss": v} for s, v in train],
                           "heldout": [{"step": s, "loss": v} for s, v, _ in held]}
    if held:
        out.update({"heldout_first": held[0][1], "heldout_last": held[-1][1], "floor": held[-1][2]})
    return out


def _gate(runs: dict[str, dict[str, Any]], cfg: MiniConfig) -> dict[str, Any]:
    arms = {}
    for arm in ("base", "fine-tuned"):
        loss = runs[arm]["loss"]
        last, floor = loss.get("heldout_last"), loss.get("floor")
        ratio = last / floor if last is not None and floor else None
        arms[arm] = {"heldout_loss": last, "floor": floor, "ratio": ratio,
                     "passed": ratio is not None and ratio < GATE_RATIO}
    return {"rule": f"held-out loss < {GATE_RATIO} x content-free floor", "mode": cfg.gate, "arms": arms,
            "passed": all(a["passed"] for a in arms.values())}


def _gate_text(gate: dict[str, Any]) -> str:
    parts = [f"{arm} held-out {a['heldout_loss']:.4f} vs floor {a['floor']:.4f} (ratio {a['ratio']:.3f})"
             if a["ratio"] is not None else f"{arm}: no held-out loss" for arm, a in gate["arms"].items()]
    return f"gate ({gate['rule']}): " + "; ".join(parts) + (": passed" if gate["passed"] else ": FAILED")


def _markdown(doc: dict[str, Any]) -> str:
    lines = ["| encoder | success % (mean ± s.e.) | evaluation episodes |", "|---|---|---|"]
    for k, v in doc["summary"].items():
        lines.append(f"| {k} | {100 * v['mean']:.1f} ± {100 * v['se']:.1f} | {doc['episodes'][k]} |")
    lines += ["", "| paired difference | points | s.e. | z | paired |", "|---|---|---|---|---|"]
    for k, v in doc["paired"].items():
        z = f"{v['mean'] / v['se']:.1f}" if v["se"] else "n/a"
        lines.append(f"| {k} | {100 * v['mean']:+.1f} | {100 * v['se']:.1f} | {z} | {'yes' if v['paired'] else 'no'} |")
    ft = doc["paired"]["fine-tuned-base"]
    lines += ["", f"pre-registered rule (|fine-tuned - base| > {DECISION_Z:g} paired s.e.): **{doc['verdict']}**",
              (f"smallest effect this run detects ({DECISION_Z:g} x paired s.e.): {100 * DECISION_Z * ft['se']:.1f} points "
               "(the paper's SCR-FT - SCR on Franka-Kitchen: +4.9)"), _gate_text(doc["gate"])]
    lines.append("fine-tuned - base after each seed chunk: " + ", ".join(
        f"{q['seeds']} seeds {100 * q['mean']:+.1f} ± {100 * q['se']:.1f}" for q in doc["sequence"]))
    if doc["resumed"]:
        spent = doc["resumed"]["seconds"]
        lines.append(f"resumed: {doc['resumed']['units']} probe units kept from an earlier run (their BC and "
                     + (f"evaluation took {spent:.0f} s then" if spent is not None else "evaluation time was not recorded")
                     + ", not in the wall time)")
    lines.append(f"wall time: {doc['wall_seconds'] / 60:.1f} min ("
                 + ", ".join(f"{k} {v:.0f} s" for k, v in doc["seconds"].items() if k != "total") + ")")
    return "\n".join(lines) + "\n"
