"""Meta-World (the `metaworld` 3.x package, v3 goal-observable tasks) as the probe sees it.

- Tasks: the SCR authors' five Meta-World tasks, `<task>-v3-goal-observable`. Success is the env's
  own `info["success"]`; the authors score it at the final step of a 500-step episode.
- Randomised resets: every `reset(seed)` draws the object/goal positions from the env's random
  reset space with a generator seeded by `seed` (`seeded_rand_vec`), so an episode is
  reproducible from its seed. metaworld 3.x's goal-observable constructor resets once and then
  sets `_freeze_rand_vec = True` (every later reset would repeat the same positions); it is set
  back to False after construction and checked after every reset.
- Cameras: `top_cap2` is the authors' camera (`mode="targetbody" target="tablelink"
  pos="-0.0 0.9 0.6"`, a world camera that only their metaworld fork has), added to the model at
  load time with MjSpec, so the installed package is not edited; the stock `corner`, `corner2`,
  `corner3` and `corner4` cameras are offered too. Frames come from a private `mujoco.Renderer`
  and are upright (row 0 is the top of the image: what the authors get from mujoco-py's
  bottom-up buffer after their vertical flip); the stock cameras are mounted with their image
  y axis pointing down, so their frames are turned by 180 degrees. The renderer has an offscreen buffer the size of the image, no multisampling and no
  shadows/reflections/skybox, as for the kitchen.
- Proprioception (4 numbers, the authors'): the first 4 dims of the observation: hand (end
  effector) position xyz (m) and the gripper opening (normalised distance of the fingers).
- Action: 4 numbers in [-1, 1]: hand xyz displacement and gripper effort.
- Privileged state (the `state` encoder): the rest of the current observation: object positions
  and quaternions (obs[4:18]) and the goal position (obs[36:39]).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ...types import PAPER_IMAGE_SIZE
from .kitchen import SimEnv, StepResult, offscreen_gl

EXTRA_HINT = ("pip install 'scr-ft[probe]' or bash scripts/setup_probe.sh (metaworld 3.1.1 pins mujoco==3.3.0; "
              "with another mujoco, pip install --no-deps metaworld==3.1.1 scipy: the pin is its only conflict)")

# probe task -> the metaworld policy class that solves it
TASKS: dict[str, str] = {
    "assembly": "SawyerAssemblyV3Policy",
    "bin-picking": "SawyerBinPickingV3Policy",
    "button-press-topdown": "SawyerButtonPressTopdownV3Policy",
    "drawer-open": "SawyerDrawerOpenV3Policy",
    "hammer": "SawyerHammerV3Policy",
}

ADDED_CAMERAS: dict[str, dict[str, Any]] = {
    "top_cap2": {"mode": "targetbody", "target": "tablelink", "pos": (-0.0, 0.9, 0.6)},
}
STOCK_CAMERAS = ("corner", "corner2", "corner3", "corner4")
CAMERAS = (*ADDED_CAMERAS, *STOCK_CAMERAS)
PROPRIO_DIM = 4
ACTION_DIM = 4
MAX_PATH_LENGTH = 500  # the authors' horizon


def require_sim():
    """Import mujoco + metaworld (EGL by default), or fail naming how to install them.

    Raises:
        ImportError: metaworld (or the probe extra) is not installed.
    """
    offscreen_gl()
    try:
        import metaworld  # noqa: F401
        import mujoco
    except ImportError as e:
        raise ImportError(f"the Meta-World probe needs metaworld 3.1.1 ({e.name} missing): {EXTRA_HINT}") from e
    return mujoco


_CLASSES: dict[str, type] = {}


def env_class(task: str) -> type:
    """`task`'s v3 class, goal-observable, with scr-ft's cameras added to the model at load time."""
    if task in _CLASSES:
        return _CLASSES[task]
    mujoco = require_sim()
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    base = ALL_V3_ENVIRONMENTS[f"{task}-v3"]

    def __init__(self):
        # what metaworld's `<task>-v3-goal-observable` constructor does (its own subclass calls
        # super(type(env), env) and cannot be subclassed again), without freezing the reset vector
        base.__init__(self)
        self._partially_observable = False
        del self.sawyer_observation_space  # a cached property that depends on observability
        self._freeze_rand_vec = False
        self._set_task_called = True
        self.reset()

    def _initialize_simulation(self):
        spec = mujoco.MjSpec.from_file(self.fullpath)
        for name, cam in ADDED_CAMERAS.items():
            spec.worldbody.add_camera(name=name, pos=list(cam["pos"]), targetbody=cam["target"],
                                      mode=mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODY)
        model = spec.compile()
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)

    cls = type(f"ScrFt{base.__name__}", (base,), {"__init__": __init__, "_initialize_simulation": _initialize_simulation})
    _CLASSES[task] = cls
    return cls


class MetaWorldEnv(SimEnv):
    """One Meta-World task with seeded randomised resets, 4-d proprio and the probe's cameras."""

    def __init__(self, task: str, cameras: tuple[str, ...] = (), image_size: int = PAPER_IMAGE_SIZE, horizon: int = 500):
        self._check(task, cameras, TASKS, CAMERAS)
        self._mj = require_sim()
        self.task, self.cameras, self.image_size, self.horizon = task, tuple(cameras), image_size, horizon
        self.u = env_class(task)()
        self.u.max_path_length = max(MAX_PATH_LENGTH, horizon + 1)  # the env raises at its own limit
        self.u._freeze_rand_vec = False  # metaworld's goal-observable constructor freezes it; ours must not
        self.u.seeded_rand_vec = True  # positions from the env's seeded generator, not numpy's global one
        self.model, self.data = self.u.model, self.u.data
        self.t, self.success, self.ever_success, self.obs = 0, False, False, None

    def reset(self, seed: int) -> StepResult:
        self.u.seed(seed)
        self.obs, _ = self.u.reset()
        if self.u._freeze_rand_vec:  # a metaworld that re-freezes on reset would repeat one episode
            raise RuntimeError(f"metaworld {self.task}: reset froze the random reset vector again")
        self.t, self.success, self.ever_success = 0, False, False
        return StepResult(self.proprio(), False, False)

    def step(self, action: np.ndarray) -> StepResult:
        self.obs, _, _, _, info = self.u.step(np.asarray(action, dtype=np.float32))
        self.t += 1
        self.success = bool(info["success"])  # scored at the final step (the authors' protocol)
        self.ever_success = self.ever_success or self.success
        return StepResult(self.proprio(), self.success, self.t >= self.horizon)

    def proprio(self) -> np.ndarray:
        return np.asarray(self.obs[:PROPRIO_DIM], dtype=np.float32)

    def task_state(self) -> np.ndarray:
        return np.concatenate([self.obs[4:18], self.obs[36:39]]).astype(np.float32)

    def _setup_renderer(self):
        super()._setup_renderer()
        mj, m = self._mj, self.model
        # the stock corner cameras are mounted upside down (their image y axis points down in the
        # world, for mujoco-py's bottom-up buffers): turn those frames by 180 degrees
        self._turn = {c: float(self.data.cam_xmat[mj.mj_name2id(m, mj.mjtObj.mjOBJ_CAMERA, c)].reshape(3, 3)[2, 1]) < 0
                      for c in CAMERAS}

    def render(self, camera: str) -> np.ndarray:
        """RGB uint8 [S, S, 3], upright, from a model camera."""
        if self._renderer is None:
            self._setup_renderer()
        img = self._render(camera)
        return np.ascontiguousarray(img[::-1, ::-1]) if self._turn[camera] else img.copy()

    def _close_sim(self) -> None:
        self.u.close()


def run_expert(env: MetaWorldEnv, seed: int, max_steps: int | None = None, extra_steps: int = 10,
               on_step=None) -> dict:
    """One episode of metaworld's own scripted policy; stops `extra_steps` after the first success.

    Returns:
        {"success", "steps", "seed"}: success is the env's `success` at the last step.
    """
    import warnings

    from metaworld import policies

    max_steps = max_steps or env.horizon
    res = env.reset(seed)
    policy = getattr(policies, TASKS[env.task])()
    after = 0
    for t in range(max_steps):
        with warnings.catch_warnings():  # "Constant(s) may be too high": the env clips, and so do we
            warnings.filterwarnings("ignore", message="Constant", category=UserWarning)
            action = np.clip(policy.get_action(env.obs), -1.0, 1.0).astype(np.float32)
        if on_step is not None:
            on_step(t, res.proprio, action)
        res = env.step(action)
        if env.ever_success:
            after += 1
            if after > extra_steps:
                break
    return {"success": bool(env.success), "steps": env.t, "seed": seed}
