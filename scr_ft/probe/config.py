"""`ProbeConfig`: a probe protocol. Defaults are the paper's Franka-Kitchen protocol; `for_suite()`
gives another suite's (its `Suite.protocol`), `quick()` the CI-sized variant."""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from ..config.parse import config_field as _f
from ..config.parse import upgrade_renamed_keys
from ..config.typed import TypedConfig
from ..errors import ConfigError
from ..types import PAPER_IMAGE_SIZE
from .envs.suites import DEFAULT_SUITE, SUITES, get_suite

PROTOCOLS = ("full", "small", "quick")


def _seed_count(text: str) -> tuple[int, ...]:
    """`--seeds 3` -> seeds (0, 1, 2); a file or override lists them (`seeds=[12345,23451]`)."""
    return tuple(range(int(text)))


@dataclass
class ProbeConfig(TypedConfig):
    config_name: ClassVar[str] = "probe config"
    # spellings as in every stage (config/parse.py): image_size, encoder_resolution, learning_rate
    renamed_keys: ClassVar[dict[str, str]] = {"lr": "learning_rate"}

    suite: str = _f(DEFAULT_SUITE, f"benchmark suite ({', '.join(SUITES)})", choices=tuple(SUITES))
    tasks: tuple[str, ...] = _f(("knob_on", "light_on", "slide_open", "hinge_open", "micro_open"),
                                "probe tasks (envs/kitchen.py TASKS maps them onto the kitchen)")
    cameras: tuple[str, ...] = _f(("left", "right", "top"), "scr-ft cameras (envs/kitchen.py CAMERAS); a policy per camera")
    demos_per_task: int = _f(25, "successful scripted demos per task")
    image_size: int = _f(PAPER_IMAGE_SIZE, "rendered side in pixels (the encoder then resizes to its own resolution)")
    epochs: int = _f(500, "BC epochs over the demo frames")
    batch_size: int = _f(128, "BC batch size")
    learning_rate: float = _f(1e-4, "BC Adam learning rate")
    lr_schedule: str = _f("constant", "BC learning rate over epochs: constant (the paper's) or cosine (to 0 at the last)")
    hidden: int = _f(256, "width of the hidden layers of the MLP")
    hidden_layers: int = _f(2, "hidden layers of the MLP")
    activation: str = _f("tanh", "MLP nonlinearity: tanh or relu")
    head_norm: str = _f("group", "BC head normalisation: group (GroupNorm in the compression layer) or batch (the SCR "
                                 "authors': BatchNorm2d there and BatchNorm1d on the MLP input)")
    history: int = _f(1, "frames whose features are concatenated (the newest last; earlier ones repeat the first)")
    compression_dim: int = _f(0, "compression layer output size; 0: the encoder's preset (2048 for franka_kitchen)")
    eval_every: int = _f(100, "epochs between closed-loop evaluations (best one counts); also after the last")
    eval_episodes: int = _f(25, "evaluation episodes per evaluation (fixed seeds, disjoint from the demos')")
    horizon: int = _f(150, "evaluation step limit (experts need 55-115 steps)")
    scene_shift: float = _f(0.0, "m: per episode the kitchen moves by U(-s, s) in x and y (demos and evaluation), "
                                 "so where to reach is seen, not felt; 0: fixed kitchen (the paper's)")
    seeds: tuple[int, ...] = _f((0, 1, 2), "training seeds; results are mean +- standard error over them",
                                cli=_seed_count, metavar="N")
    seed_chunk: int = _f(0, "seeds trained and evaluated together; each chunk's rows are kept in <out>/units, so a "
                            "killed probe resumes (--resume) after its last finished chunk; 0: all of an encoder's seeds")
    parallel_envs: int = _f(0, "evaluation episodes run in lockstep (over cameras, seeds and episodes), so the encoder "
                               "sees batches; 0: 75 on CUDA (3 seeds x 25 episodes), 8 on CPU")
    env_workers: int = _f(-1, "processes that step (and render, for image encoders) the evaluation envs (rendering is the "
                              "CPU cost); -1: one per core on a CPU, none on CUDA; 0: in this process")
    encoder_resolution: int = _f(0, "resize images to this side before an encoder whose model records no trained "
                                    "resolution (plain SD, older exports); 0: the encoder's own (256). An export "
                                    "is encoded at the side it was trained at")
    encode_batch: int = _f(32, "images per encoder forward")
    video_episodes: int = _f(2, "episodes of the best evaluation saved as MP4 per task x camera (first seed)")
    out: str = _f(f"probes/{DEFAULT_SUITE}", "output folder: results.json/.csv/.png, videos/")
    demos_dir: str = _f("", "demos folder (default: <out>/demos; generated when missing)")
    cache_dir: str = _f("", "feature cache (default: <out>/features); '-' disables it")
    cpu_threads: int = _f(0, "torch CPU threads during the probe; 0: torch's default (1 is faster on a busy machine)")
    bc_threads: int = _f(0, "BC trains the seeds x cameras of a task in this many stacks side by side, one thread "
                            "each (the env workers are idle then); 0: one per core")
    device: str = _f("", "torch device for the encoder and BC (default: cuda when available)")
    dtype: str = _f("", "encoder dtype fp32/fp16/bf16 (default: fp16 on CUDA, fp32 on CPU)")

    @classmethod
    def for_suite(cls, suite: str = DEFAULT_SUITE, quick: bool = False, protocol: str | None = None,
                  source: str | None = None, **overrides: Any) -> ProbeConfig:
        """The suite's protocol, then `overrides`. `protocol`: `full` (the published one, default),
        `small` (the CPU protocol, where the suite has one) or `quick` (= `quick=True`). `source`
        names where the overrides came from in error messages (a --config file).

        Raises:
            ValueError: unknown suite or protocol, or one the suite does not define.
        """
        name = protocol or ("quick" if quick else "full")
        if name not in PROTOCOLS:
            raise ValueError(f"protocol {name!r} unknown; choose from {', '.join(PROTOCOLS)}")
        s = get_suite(suite)
        variant = {"full": {}, "small": s.small, "quick": s.quick}[name]
        if variant is None:
            raise ValueError(f"protocol {name!r} is not defined for the {suite} suite")
        where = f"{source or 'probe config'} ({suite}, {name} protocol)"
        problems: list[str] = []
        overrides = upgrade_renamed_keys(cls, overrides, "", problems, where)  # `lr` must replace the protocol's value
        if problems:
            raise ConfigError(where, problems)
        return cls.from_dict({**s.protocol, **variant, **overrides, "suite": suite}, source=where)

    @property
    def lr(self) -> float:
        """Deprecated: `learning_rate`."""
        warnings.warn("ProbeConfig.lr is deprecated, use learning_rate", FutureWarning, stacklevel=2)
        return self.learning_rate

    @classmethod
    def quick(cls, **overrides: Any) -> ProbeConfig:
        """Minutes on a CPU: 1 task, 1 camera, few demos, epochs and rollouts, 128 px."""
        return cls.for_suite(overrides.pop("suite", DEFAULT_SUITE), quick=True, **overrides)

    @classmethod
    def small(cls, **overrides: Any) -> ProbeConfig:
        """The CPU protocol (chosen by measurement, see docs/probes.md, the settings tried):
        2 tasks, 1 camera, 20 demos, 64 px, 100 epochs, one evaluation of the final policy (10 episodes), 3 seeds."""
        return cls.for_suite(overrides.pop("suite", DEFAULT_SUITE), protocol="small", **overrides)

    @classmethod
    def protocol(cls, name: str, **overrides: Any) -> ProbeConfig:
        """`full` (the paper's), `small` or `quick` of a suite (`suite=`, default franka-kitchen).

        Raises:
            ValueError: unknown protocol.
        """
        return cls.for_suite(overrides.pop("suite", DEFAULT_SUITE), protocol=name, **overrides)

    def problems(self) -> list[str]:
        if self.suite not in SUITES:
            return [f"suite: {self.suite!r} unknown; choose from {', '.join(SUITES)}"]
        TASKS, CAMERAS = SUITES[self.suite].tasks, SUITES[self.suite].cameras
        p = []
        p += [f"tasks: {t!r} unknown (choose from {', '.join(TASKS)})" for t in self.tasks if t not in TASKS]
        p += [f"cameras: {c!r} unknown (choose from {', '.join(CAMERAS)})" for c in self.cameras if c not in CAMERAS]
        if not self.tasks:
            p.append("tasks: empty")
        if not self.cameras:
            p.append("cameras: empty")
        if self.env_workers < -1:
            p.append(f"env_workers: must be >= -1 (-1: automatic), got {self.env_workers}")
        if self.parallel_envs < 0:
            p.append(f"parallel_envs: must be >= 0 (0: automatic), got {self.parallel_envs}")
        for name in ("demos_per_task", "epochs", "batch_size", "hidden", "hidden_layers", "history", "eval_episodes",
                     "horizon", "encode_batch"):
            if getattr(self, name) < 1:
                p.append(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.image_size < 16:
            p.append(f"image_size: must be >= 16, got {self.image_size}")
        if self.lr_schedule not in ("constant", "cosine"):
            p.append(f"lr_schedule: {self.lr_schedule!r} unknown; choose constant or cosine")
        if self.head_norm not in ("group", "batch"):
            p.append(f"head_norm: {self.head_norm!r} unknown; choose group or batch")
        if self.seed_chunk < 0:
            p.append(f"seed_chunk: must be >= 0 (0: all seeds at once), got {self.seed_chunk}")
        if self.bc_threads < 0:
            p.append(f"bc_threads: must be >= 0 (0: one per core), got {self.bc_threads}")
        if self.activation not in ("tanh", "relu"):
            p.append(f"activation: {self.activation!r} unknown; choose tanh or relu")
        p += SUITES[self.suite].option_problems(scene_shift=self.scene_shift)
        if self.learning_rate <= 0:
            p.append(f"learning_rate: must be > 0, got {self.learning_rate}")
        if not self.seeds:
            p.append("seeds: give at least one")
        return p

    def demo_config(self, **overrides: Any):
        """The demos this protocol reads (its suite, tasks, cameras, demo count, rendered side and scene
        shift) as a `DemoConfig` for `write_demos`; `overrides` replace any of them. The one place the
        probe's settings become the demo writer's."""
        from .envs.demos import DemoConfig

        return DemoConfig(**{"suite": self.suite, "tasks": tuple(self.tasks), "cameras": tuple(self.cameras),
                             "per_task": self.demos_per_task, "image_size": self.image_size,
                             "scene_shift": self.scene_shift, **overrides})

    def resolve(self) -> ProbeConfig:
        """A copy with the derived defaults filled in."""
        self.validate()
        c = dataclasses.replace(self, tasks=tuple(self.tasks), cameras=tuple(self.cameras), seeds=tuple(self.seeds))
        c.demos_dir = c.demos_dir or str(Path(c.out) / "demos")
        c.cache_dir = c.cache_dir or str(Path(c.out) / "features")
        if not c.device:
            import torch

            c.device = "cuda" if torch.cuda.is_available() else "cpu"
        if not c.parallel_envs:
            c.parallel_envs = 75 if c.device.startswith("cuda") else 8
        if c.env_workers < 0:
            from .envs.pool import auto_workers

            c.env_workers = auto_workers(c.device)
        if not c.bc_threads:
            from .envs.demos import cpu_cores

            c.bc_threads = cpu_cores()
        return c

    @classmethod
    def from_spec(cls, spec: str, **overrides: Any) -> ProbeConfig:
        """`franka-kitchen` or `metaworld,quick`: one suite (see `from_specs` for several).

        Raises:
            ValueError: unknown suite or option, or more than one suite.
        """
        configs = cls.from_specs(spec, **overrides)
        if len(configs) > 1:
            raise ValueError(f"probe {spec!r}: one suite expected, got {[c.suite for c in configs]}")
        return configs[0]

    @classmethod
    def from_specs(cls, spec: str, **overrides: Any) -> list[ProbeConfig]:
        """`metaworld,franka-kitchen[,quick]` (the export hook's syntax): one config per suite, in order.

        Raises:
            ValueError: unknown suite or option.
        """
        parts = [s.strip() for s in spec.split(",") if s.strip()]
        suites = [p for p in parts if p in SUITES]
        bad = [p for p in parts if p not in SUITES and p != "quick"]
        if not suites or bad:
            raise ValueError(f"probe {spec!r}: give suites ({', '.join(SUITES)}) and optionally 'quick', e.g. "
                             f"metaworld,franka-kitchen,quick" + (f"; unknown: {bad}" if bad else ""))
        quick = "quick" in parts
        return [cls.for_suite(s, quick=quick, **overrides) for s in dict.fromkeys(suites)]
