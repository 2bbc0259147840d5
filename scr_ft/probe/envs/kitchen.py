"""Franka Kitchen (gymnasium-robotics `FrankaKitchen-v1`) as the probe sees it.

The paper's five tasks map onto this kitchen as follows; success is the environment's own
completion test, `||qpos[idx] - goal|| < 0.3` (`info['episode_task_completions']`):

    probe task   env task          qpos idx   goal
    knob_on      bottom burner     11:13      [-0.88, -0.01]  (knob_Joint_2 + its burner)
    light_on     light switch      17:19      [-0.69, -0.05]
    slide_open   slide cabinet     19         0.37
    hinge_open   hinge cabinet     20:22      [0, 1.45]       (the env opens the right-hand door)
    micro_open   microwave         22         -0.75

Episodes are randomised from a seed (the env's reset is deterministic; its seed only changes
observation noise): the 7 arm joints get U(-0.2, 0.2) rad and the articulated objects small
offsets that never move them towards their goals. With `scene_shift` > 0 the whole kitchen (the
`desk` body, which carries every articulated object) also moves by U(-shift, shift) m in x and y,
so where to reach is visible in the image but not in proprioception; `task_state` then appends the
shift, so the privileged `state` policy still knows everything.

Cameras are scr-ft's own: three fixed free-camera poses (`CAMERAS`) rendered with a private
`mujoco.Renderer`, so the installed package is not edited. Rendering uses an offscreen buffer
the size of the image, no multisampling, and no shadows/reflections/skybox: the model's own
settings render ~100x slower on a CPU (Mesa llvmpipe).

Proprioception (24 numbers): joint positions (9, as observed, with the env's noise), joint
velocities (9, observed), end-effector site position (3, m, world) and orientation (3, XYZ Euler
angles of the `end_effector` site, rad).
"""

from __future__ import annotations

import contextlib
import copy
import importlib.util
import logging
import os
import sys
import threading
from dataclasses import dataclass
from typing import Any, Self

import numpy as np

from ...demo_format import INSTRUCTIONS  # noqa: F401 - each task's instruction, re-exported
from ...types import PAPER_IMAGE_SIZE

EXTRA_HINT = "pip install 'scr-ft[probe]' (gymnasium, gymnasium-robotics, mujoco<3.12) or bash scripts/setup_probe.sh"

TASKS: dict[str, str] = {
    "knob_on": "bottom burner",
    "light_on": "light switch",
    "slide_open": "slide cabinet",
    "hinge_open": "hinge cabinet",
    "micro_open": "microwave",
}

# lookat (x, y, z), distance, azimuth, elevation: three fixed views of the whole workspace
CAMERAS: dict[str, dict[str, Any]] = {
    "left": {"lookat": (-0.4, 0.5, 2.25), "distance": 2.3, "azimuth": 55.0, "elevation": -25.0},
    "right": {"lookat": (-0.4, 0.5, 2.25), "distance": 2.3, "azimuth": 125.0, "elevation": -25.0},
    "top": {"lookat": (-0.4, 0.45, 2.2), "distance": 2.2, "azimuth": 90.0, "elevation": -55.0},
}

ARM_PERTURB = 0.2  # rad, each of the 7 arm joints
OBJECT_PERTURB = 0.02  # rad or m, each object joint, clipped inside its range away from the goal
PROPRIO_DIM = 24


def offscreen_gl() -> None:
    """MuJoCo's GL backend before mujoco is imported: EGL unless the user chose (osmesa needs PyOpenGL told)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    if os.environ["MUJOCO_GL"] == "osmesa":
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


def load_triton_before_gl() -> None:
    """Import triton, when it is installed, before this process makes its first GL context.

    Mesa's llvmpipe (EGL/OSMesa on a CPU) loads its own libLLVM when a context is made; triton's
    libtriton.so (PyPI's default CUDA torch ships triton, and diffusers -> torch._dynamo imports it)
    segfaults in its initialisers when loaded after that, and works when loaded before. Every probe
    command renders before it imports the encoder, so the renderer takes triton first (0.3 s, once).
    """
    if "triton" in sys.modules or importlib.util.find_spec("triton") is None:
        return
    try:
        import triton  # noqa: F401
    except Exception as e:  # noqa: BLE001 - a broken triton is torch's concern; torch copes without it
        logging.getLogger(__name__).debug("triton is installed but does not import: %s", e)


def require_sim():
    """Import mujoco + gymnasium-robotics (EGL by default), or fail naming the extra.

    Raises:
        ImportError: the `probe` extra is not installed.
    """
    offscreen_gl()
    try:
        import gymnasium as gym
        import gymnasium_robotics
        import mujoco
    except ImportError as e:
        raise ImportError(f"the Franka-Kitchen probe needs the 'probe' extra ({e.name} missing): {EXTRA_HINT}") from e
    major, minor = (int(x) for x in mujoco.__version__.split(".")[:2])
    if (major, minor) >= (3, 12):
        raise ImportError(f"mujoco {mujoco.__version__}: FrankaKitchen-v1 fails on mujoco >= 3.12; "
                          f"pip install 'mujoco<3.12'")
    gym.register_envs(gymnasium_robotics)
    return gym, mujoco


def sim_available() -> str | None:
    """None when the simulator imports, else the reason (for test skips)."""
    try:
        require_sim()
    except ImportError as e:
        return str(e)
    return None


@dataclass
class StepResult:
    proprio: np.ndarray  # [24] float32
    success: bool  # the task has been completed at some step of this episode
    done: bool  # horizon reached


# A kitchen's MJCF (FrankaKitchen-v1's kitchen and arm meshes) takes ~0.5 s of CPU to compile, and an
# EnvPool worker makes up to 38 kitchens. The first compile in a process is kept; every kitchen then
# gets its own copy of it (mj_copyModel: every array of the model, so the same physics and the same
# pixels; ~0.07 s). Each env still owns its model: the moving kitchen writes its desk's position.
_COMPILED: dict[tuple, Any] = {}
_COMPILE_LOCK = threading.Lock()


@contextlib.contextmanager
def compiled_once(mujoco):
    """Inside, `mujoco.MjModel.from_xml_path(path)` returns a copy of the model this process compiled
    from that file before (the file's path, size and mtime as the key); other calls pass through."""
    with _COMPILE_LOCK:
        raw = mujoco.MjModel.__dict__["from_xml_path"]
        real = mujoco.MjModel.from_xml_path

        def from_xml_path(filename, *args, **kwargs):
            if args or kwargs:  # an assets dictionary: not a plain file, compiled as asked
                return real(filename, *args, **kwargs)
            st = os.stat(filename)
            key = (os.path.realpath(filename), st.st_size, st.st_mtime_ns)
            if key not in _COMPILED:
                _COMPILED[key] = real(filename)
            return copy.deepcopy(_COMPILED[key])

        mujoco.MjModel.from_xml_path = staticmethod(from_xml_path)
        try:
            yield
        finally:
            mujoco.MjModel.from_xml_path = raw


class SimEnv:
    """What every suite's env shares: argument checks, an offscreen renderer sized to the image
    (the models' own settings render ~100x slower on a CPU), close() and the context manager.
    A subclass sets `model`, `data`, `image_size`, `_mj` and implements `render(camera)`."""

    _renderer = None

    @staticmethod
    def _check(task: str, cameras: tuple[str, ...], tasks, all_cameras) -> None:
        if task not in tasks:
            raise ValueError(f"task {task!r} unknown; choose from {', '.join(tasks)}")
        bad = [c for c in cameras if c not in all_cameras]
        if bad:
            raise ValueError(f"cameras {bad} unknown; choose from {', '.join(all_cameras)}")

    def _setup_renderer(self) -> None:
        load_triton_before_gl()  # the one place a GL context is made, for every suite
        m, s = self.model, self.image_size
        m.vis.global_.offwidth, m.vis.global_.offheight = s, s  # a default 2560x1920 buffer is slow
        m.vis.quality.offsamples = 0
        m.vis.quality.shadowsize = 0
        self._renderer = self._mj.Renderer(m, s, s)

    def _render(self, camera) -> np.ndarray:
        """RGB uint8 [S, S, 3] (a view into the renderer's buffer) from a camera name or MjvCamera."""
        if self._renderer is None:
            self._setup_renderer()
        mj, r = self._mj, self._renderer
        r.update_scene(self.data, camera=camera)
        flags = r.scene.flags
        flags[mj.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mj.mjtRndFlag.mjRND_REFLECTION] = 0
        flags[mj.mjtRndFlag.mjRND_SKYBOX] = 0
        return r.render()

    def render_all(self) -> dict[str, np.ndarray]:
        return {c: self.render(c) for c in self.cameras}

    def _close_sim(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()  # before interpreter exit, or EGL complains
            self._renderer = None
        self._close_sim()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# One renderer per process, task and image size, shared by its kitchens (an EnvPool worker holds
# several): making one (a GL context, the kitchen's meshes uploaded) costs ~30 frames on llvmpipe.
# Each frame's scene comes from the env's own data (poses, the moved desk); the model only lends
# meshes and materials, the same in every kitchen: the same pixels (tests/probe/test_frames.py).
_SHARED_RENDERERS: dict[tuple[str, int], list] = {}  # key -> [renderer, envs using it]


class KitchenEnv(SimEnv):
    """One task of Franka Kitchen, with randomised resets, proprio and scr-ft's cameras."""

    def __init__(self, task: str, cameras: tuple[str, ...] = (), image_size: int = PAPER_IMAGE_SIZE, horizon: int = 200,
                 scene_shift: float = 0.0):
        self._check(task, cameras, TASKS, CAMERAS)
        gym, self._mj = require_sim()
        self.task, self.env_task, self.cameras = task, TASKS[task], tuple(cameras)
        self.image_size, self.horizon = image_size, horizon
        # terminate ourselves: a demo may go on past the threshold, an evaluation stops at success
        with compiled_once(self._mj):
            self.gym_env = gym.make("FrankaKitchen-v1", tasks_to_complete=[self.env_task],
                                    terminate_on_tasks_completed=False, remove_task_when_completed=False,
                                    max_episode_steps=10_000, disable_env_checker=True)
        self.u = self.gym_env.unwrapped
        self.robot = self.u.robot_env
        self.model, self.data = self.u.model, self.u.data
        self.dt = float(self.robot.dt)
        self._ee = self._mj.mj_name2id(self.model, self._mj.mjtObj.mjOBJ_SITE, "end_effector")
        self.t, self.success, self._obs = 0, False, None
        self.scene_shift = float(scene_shift)
        self._desk = self._mj.mj_name2id(self.model, self._mj.mjtObj.mjOBJ_BODY, "desk")
        self._desk_pos = self.model.body_pos[self._desk].copy()
        self.shift = np.zeros(2)

    # ------------------------------------------------------------------------------------------
    def reset(self, seed: int) -> StepResult:
        self.gym_env.reset(seed=seed)
        rng = np.random.default_rng([seed, 7])
        qpos, qvel = self.data.qpos.copy(), self.data.qvel.copy()
        lo, hi = self.model.jnt_range[:7, 0], self.model.jnt_range[:7, 1]
        qpos[:7] = np.clip(qpos[:7] + rng.uniform(-ARM_PERTURB, ARM_PERTURB, 7), lo, hi)
        for j in range(9, self.model.njnt):
            if self.model.jnt_type[j] not in (2, 3):  # slide, hinge; the kettle's free joint stays
                continue
            a = self.model.jnt_qposadr[j]
            jlo, jhi = self.model.jnt_range[j]
            # objects start closed; a positive or negative nudge stays inside the range (away from goals)
            qpos[a] = np.clip(qpos[a] + rng.uniform(-OBJECT_PERTURB, OBJECT_PERTURB), jlo, jhi)
        if self.scene_shift > 0:  # drawn after the joints, so a shift leaves the other draws unchanged
            self.shift = rng.uniform(-self.scene_shift, self.scene_shift, 2)
            self.model.body_pos[self._desk] = self._desk_pos + np.array([*self.shift, 0.0])
        self.robot.set_state(qpos, qvel)
        self._obs = self.robot._get_obs()  # refreshes the env's servo reference (its last observed qpos)
        self.t, self.success = 0, False
        return StepResult(self.proprio(self._obs), False, False)

    def step(self, action: np.ndarray) -> StepResult:
        obs, _, _, _, info = self.gym_env.step(np.asarray(action, dtype=np.float64))
        self._obs = obs["observation"][:18]
        self.t += 1
        self.success = self.success or self.env_task in info["episode_task_completions"]
        return StepResult(self.proprio(self._obs), self.success, self.t >= self.horizon)

    def proprio(self, robot_obs: np.ndarray) -> np.ndarray:
        site_mat = self.data.site_xmat[self._ee].reshape(3, 3)
        return np.concatenate([robot_obs[:18], self.data.site_xpos[self._ee], mat_to_euler_xyz(site_mat)]
                              ).astype(np.float32)

    def task_state(self) -> np.ndarray:
        """The privileged state of the task's object: its qpos entries (for the state sanity check)."""
        from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_INDICES

        state = self.data.qpos[OBS_ELEMENT_INDICES[self.env_task]]
        if self.scene_shift > 0:
            state = np.concatenate([state, self.shift])
        return state.astype(np.float32)

    # ------------------------------------------------------------------------------------------
    def _setup_renderer(self):
        key = (self.task, self.image_size)
        entry = _SHARED_RENDERERS.get(key)
        if entry is None:
            super()._setup_renderer()
            entry = _SHARED_RENDERERS[key] = [self._renderer, 0]
        self._renderer, self._shared_key = entry[0], key
        entry[1] += 1
        mj = self._mj
        self._cams = {}
        for name, pose in CAMERAS.items():
            cam = mj.MjvCamera()
            cam.type = mj.mjtCamera.mjCAMERA_FREE
            cam.lookat[:] = pose["lookat"]
            cam.distance, cam.azimuth, cam.elevation = pose["distance"], pose["azimuth"], pose["elevation"]
            self._cams[name] = cam

    def render(self, camera: str) -> np.ndarray:
        """RGB uint8 [S, S, 3] from one of scr-ft's cameras."""
        if self._renderer is None:
            self._setup_renderer()
        return self._render(self._cams[camera]).copy()

    def close(self) -> None:
        key = getattr(self, "_shared_key", None)
        if key is not None and self._renderer is not None:
            self._renderer = None
            entry = _SHARED_RENDERERS[key]
            entry[1] -= 1
            if entry[1] == 0:  # the last kitchen of this process closes it, before interpreter exit
                del _SHARED_RENDERERS[key]
                entry[0].close()
        super().close()

    def _close_sim(self) -> None:
        self.gym_env.close()


def mat_to_euler_xyz(m: np.ndarray) -> np.ndarray:
    """Rotation matrix -> intrinsic XYZ Euler angles (R = Rx Ry Rz)."""
    sy = float(np.clip(m[0, 2], -1.0, 1.0))
    return np.array([np.arctan2(-m[1, 2], m[2, 2]), np.arcsin(sy), np.arctan2(-m[0, 1], m[0, 0])])
