"""The probe's benchmark suites behind one interface: `Suite` and the registry `SUITES`.

A suite names its simulator (an env factory with `reset(seed)`, `step(action)`, `render(camera)`,
`task_state()`, `close()`), its tasks and cameras, its scripted expert, the shape of its
proprioception and actions, the protocol's defaults (`ProbeConfig` fields) and a CI-sized
`--quick` variant. Everything else (demos on disk, the feature cache, BC, evaluation, reports,
the export and train hooks) is shared. The simulators are imported only when an env is made.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any

from . import kitchen, metaworld


def _load(ref: str):
    module, name = ref.split(":")
    return getattr(importlib.import_module(module), name)


@dataclass(frozen=True)
class Suite:
    name: str
    title: str  # the first words of its results table's note (model cards, logs)
    tasks: tuple[str, ...]
    cameras: tuple[str, ...]  # every camera it offers
    default_cameras: tuple[str, ...]
    proprio_dim: int
    action_dim: int
    proprio_doc: str
    preset: str  # SCREncoder preset of the benchmark (the paper's per-benchmark table)
    demo_horizon: int  # expert step limit when writing demos
    success_at_end: bool  # evaluation scores success at the final step (else: once reached, and stops)
    env_factory: str  # "module:callable(task, cameras=(), image_size=256, horizon=...)"
    expert: str  # "module:callable(env, seed, max_steps=None, on_step=None) -> {success, steps, seed}"
    sim: str  # "module:callable()" raising ImportError naming what to install
    protocol: dict[str, Any] = field(default_factory=dict)  # ProbeConfig fields of the full protocol
    quick: dict[str, Any] = field(default_factory=dict)  # ProbeConfig fields of --quick
    small: dict[str, Any] | None = None  # ProbeConfig fields of --protocol small; None: not defined
    # its env's own settings (ProbeConfig / DemoConfig fields, >= 0, 0: off), name -> what it does
    options: dict[str, str] = field(default_factory=dict)
    control_hz: float = 12.5  # env steps per simulated second (the kitchen's step is 0.08 s)
    robot: str = "franka"  # the arm (a LeRobot dataset's robot_type)

    def make_env(self, task: str, cameras: tuple[str, ...] = (), image_size: int = 256, horizon: int | None = None,
                 **options: Any):
        """`options`: suite-specific env settings (`Suite.options`; Franka-Kitchen: scene_shift)."""
        return _load(self.env_factory)(task, cameras, image_size, horizon or self.demo_horizon, **options)

    def env_options(self, **values: float) -> dict[str, float]:
        """The settings of `values` that are on (non-zero), as `make_env` takes them."""
        return {k: v for k, v in values.items() if v}

    def option_problems(self, **values: float) -> list[str]:
        """One message per bad suite setting: below 0, or on (non-zero) for a suite without it. The one
        check of these settings, for every config that carries them."""
        p = []
        for name, value in values.items():
            if value < 0:
                p.append(f"{name}: must be >= 0, got {value}")
            elif value and name not in self.options:
                what = next((s.options[name] for s in SUITES.values() if name in s.options), "unknown setting")
                p.append(f"{name}: {what}; the {self.name} suite has no such setting")
        return p

    def run_expert(self, env, seed: int, **kwargs) -> dict:
        return _load(self.expert)(env, seed, **kwargs)

    def require_sim(self):
        return _load(self.sim)()

    def sim_available(self) -> str | None:
        try:
            self.require_sim()
        except ImportError as e:
            return str(e)
        return None


FRANKA_KITCHEN = Suite(
    name="franka-kitchen",
    title="Franka-Kitchen probe (scr-ft, offline MuJoCo kitchen, scripted demos)",
    tasks=tuple(kitchen.TASKS), cameras=tuple(kitchen.CAMERAS), default_cameras=tuple(kitchen.CAMERAS),
    proprio_dim=kitchen.PROPRIO_DIM, action_dim=9,
    proprio_doc="joint pos (9, observed) + joint vel (9, observed) + end-effector position (3) + XYZ Euler angles (3)",
    preset="franka_kitchen", demo_horizon=200, success_at_end=False,
    env_factory="scr_ft.probe.envs.kitchen:KitchenEnv", expert="scr_ft.probe.envs.kitchen_expert:run_expert",
    sim="scr_ft.probe.envs.kitchen:require_sim",
    protocol={},  # ProbeConfig's own defaults are this suite's (the paper's)
    quick={"tasks": ("light_on",), "cameras": ("left",), "demos_per_task": 4, "image_size": 128, "epochs": 40,
           "eval_every": 40, "eval_episodes": 4, "horizon": 80, "encoder_resolution": 128, "seeds": (0,),
           "parallel_envs": 4, "learning_rate": 1e-3, "video_episodes": 1, "out": "probes/franka-kitchen-quick"},
    # --protocol small: chosen by measurement (docs/probes.md: the settings tried)
    # the moving kitchen (scene_shift): where to reach must be seen. knob_on: the task whose privileged-state
    # policy is steadiest and beats the pooled pixels (slide_open's does not; light_on's and hinge_open's are
    # erratic). 20 episodes per evaluation: the spread over BC seeds is mostly evaluation noise
    small={"tasks": ("knob_on",), "cameras": ("left",), "demos_per_task": 20, "image_size": 64,
           "encoder_resolution": 64, "epochs": 100, "eval_every": 100, "eval_episodes": 20, "horizon": 120,
           "seeds": (0, 1, 2), "parallel_envs": 20, "learning_rate": 1e-3, "scene_shift": 0.1, "video_episodes": 1,
           "cpu_threads": 1, "out": "probes/franka-kitchen-small"},
    options={"scene_shift": "moves the Franka kitchen (m, per episode, in x and y)"},
)

METAWORLD = Suite(
    name="metaworld",
    title="Meta-World probe (scr-ft, metaworld 3.1.1 v3 tasks, metaworld's scripted policies)",
    tasks=tuple(metaworld.TASKS), cameras=metaworld.CAMERAS, default_cameras=("top_cap2",),
    proprio_dim=metaworld.PROPRIO_DIM, action_dim=metaworld.ACTION_DIM,
    proprio_doc="first 4 dims of the observation: hand position (3) + gripper opening (1)",
    preset="metaworld", demo_horizon=metaworld.MAX_PATH_LENGTH, success_at_end=True,
    control_hz=80.0, robot="sawyer",  # frame_skip 5 x 2.5 ms
    env_factory="scr_ft.probe.envs.metaworld:MetaWorldEnv", expert="scr_ft.probe.envs.metaworld:run_expert",
    sim="scr_ft.probe.envs.metaworld:require_sim",
    # the SCR authors' Metaworld_BC_config.yaml
    protocol={"tasks": tuple(metaworld.TASKS), "cameras": ("top_cap2",), "demos_per_task": 25, "image_size": 256,
              "epochs": 100, "batch_size": 256, "learning_rate": 1e-3, "hidden": 256, "hidden_layers": 3, "activation": "relu",
              "history": 3, "eval_every": 10, "eval_episodes": 25, "horizon": 500,
              "seeds": (12345, 23451, 34512), "out": "probes/metaworld"},
    quick={"tasks": ("button-press-topdown",), "demos_per_task": 4, "image_size": 128, "encoder_resolution": 128,
           "epochs": 40, "eval_every": 40, "eval_episodes": 4, "horizon": 100, "seeds": (12345,),
           "parallel_envs": 4, "video_episodes": 1, "out": "probes/metaworld-quick"},
)

SUITES: dict[str, Suite] = {s.name: s for s in (FRANKA_KITCHEN, METAWORLD)}


def get_suite(name: str) -> Suite:
    """Raises: ValueError naming the suites."""
    if name not in SUITES:
        raise ValueError(f"suite {name!r} unknown; choose from {', '.join(SUITES)}")
    return SUITES[name]
