"""Scripted demonstrations on disk (format version 1): Parquet + JPEG, one file per episode.

    <demos>/
      demos.json                          summary, written last: config, per-task expert success
      <task>/episode_00000.parquet        one row per step (DEMO_SCHEMA); written atomically, so
      <task>/episode_00001.parquet        a killed run resumes after its last complete episode

A row is the observation the expert acted on and the action it took: proprio (the suite's: 24
for Franka-Kitchen, see kitchen.py; 4 for Meta-World, see metaworld.py), the task object's
privileged state, the action (9; 4) and one JPEG per camera (`image_<camera>`,
RGB, image_size x image_size). Only successful episodes are kept; `demos.json` counts the
failed tries per task, so the expert's success rate is on record. Evaluation frames go through
the same JPEG round trip (`jpeg_roundtrip`), so a policy never sees a different image pipeline.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ... import __version__
from ...config.parse import config_field as _f
from ...config.typed import TypedConfig
from ...demo_format import EPISODE_PATTERN, FORMAT_VERSION, SUMMARY_FILE, read_summary
from ...fs import write_json_atomic, write_parquet_atomic
from .suites import SUITES

log = logging.getLogger(__name__)

JPEG_QUALITY = 95
DEMO_SEED_BASE = 0  # demo episode seeds: base + k; evaluation uses EVAL_SEED_BASE + k (never overlapping)
EVAL_SEED_BASE = 1_000_000


def demo_schema(cameras: tuple[str, ...], proprio_dim: int = 24, action_dim: int = 9) -> pa.Schema:
    fields = [
        pa.field("episode_index", pa.int64(), nullable=False),
        pa.field("seed", pa.int64(), nullable=False),  # env.reset(seed) reproduces the start
        pa.field("frame_index", pa.int64(), nullable=False),
        pa.field("proprio", pa.list_(pa.float32(), proprio_dim), nullable=False),
        pa.field("state", pa.list_(pa.float32()), nullable=False),  # task object's privileged state
        pa.field("action", pa.list_(pa.float32(), action_dim), nullable=False),
        pa.field("success", pa.bool_(), nullable=False),  # task completed at or before this step
    ]
    fields += [pa.field(f"image_{c}", pa.binary(), nullable=False) for c in cameras]
    return pa.schema(fields, metadata={"scr_ft_demo_format_version": str(FORMAT_VERSION)})


@dataclass
class DemoConfig(TypedConfig):
    config_name: ClassVar[str] = "demo config"

    suite: str = _f("franka-kitchen", f"benchmark suite ({', '.join(SUITES)})", choices=tuple(SUITES))
    tasks: tuple[str, ...] = _f((), "comma list of tasks (default: every task of the suite)")
    cameras: tuple[str, ...] | None = _f(None, "comma list (default: the suite's default cameras, kitchen "
                                               "left,right,top, metaworld top_cap2; '' for none)")
    # the flag speaks ProbeConfig's word (demos_per_task); the field keeps the demos.json one
    per_task: int = _f(25, "successful demos kept per task, as in scr-ft probe", flag="--demos-per-task")
    image_size: int = _f(256, "rendered side in pixels")
    max_tries: int = _f(3, "x demos per task: seeds tried before giving up on a task")
    horizon: int = _f(0, "expert step limit; 0: the suite's (200 kitchen, 500 Meta-World)")
    scene_shift: float = _f(0.0, "m: the kitchen moves by up to this in x and y per episode (kitchen.KitchenEnv)")
    seed_base: int = _f(DEMO_SEED_BASE, "episode seeds: seed_base + k (another range keeps demo sets disjoint)")

    def resolve(self) -> DemoConfig:
        """A copy with the suite's defaults filled in. Raises: ConfigError (a ValueError) naming every bad field."""
        from dataclasses import replace

        from .suites import get_suite

        s = get_suite(self.suite)
        c = replace(self, tasks=tuple(self.tasks or s.tasks),
                    cameras=tuple(s.default_cameras if self.cameras is None else self.cameras),
                    horizon=self.horizon or s.demo_horizon)
        c.validate()
        return c

    def problems(self) -> list[str]:
        from .suites import get_suite

        s = get_suite(self.suite)
        TASKS, CAMERAS = s.tasks, s.cameras
        p = [f"tasks: {t!r} unknown (choose from {', '.join(TASKS)})" for t in self.tasks if t not in TASKS]
        p += [f"cameras: {c!r} unknown (choose from {', '.join(CAMERAS)})" for c in self.cameras if c not in CAMERAS]
        if self.per_task < 1:
            p.append("per_task: must be >= 1")
        if self.image_size < 16:
            p.append("image_size: must be >= 16")
        p += s.option_problems(scene_shift=self.scene_shift)
        return p


def jpeg_bytes(rgb: np.ndarray) -> bytes:
    from ...media import encode_jpeg

    return encode_jpeg(np.ascontiguousarray(rgb[..., ::-1]), JPEG_QUALITY)  # OpenCV wants BGR


def jpeg_decode(data: bytes) -> np.ndarray:
    from ...media.image import decode_image

    return np.ascontiguousarray(decode_image(data, "demo frame")[..., ::-1])


def jpeg_roundtrip(rgb: np.ndarray) -> np.ndarray:
    return jpeg_decode(jpeg_bytes(rgb))


def write_demos(out: str | Path, cfg: DemoConfig, progress: bool = True, workers: int = -1) -> dict:
    """Generate (or finish) the demos of every task; returns the summary written to demos.json.

    `workers`: processes writing tasks side by side (the expert's rendering is single-threaded);
    -1: one per core; 0 or 1: in this process. The episodes do not depend on it."""
    from .suites import get_suite

    cfg = cfg.resolve()
    suite = get_suite(cfg.suite)
    out = Path(out)
    old = read_summary(out, missing_ok=True)
    if old is not None and old.get("suite", "franka-kitchen") != cfg.suite:
        raise ValueError(f"{out}: holds {old.get('suite', 'franka-kitchen')} demos; use another --out for {cfg.suite}")
    if old is not None and (tuple(old["config"]["cameras"]) != tuple(cfg.cameras)
                            or old["config"]["image_size"] != cfg.image_size
                            or old["config"].get("scene_shift", 0.0) != cfg.scene_shift):
        raise ValueError(f"{out}: holds demos with cameras {old['config']['cameras']} at "
                         f"{old['config']['image_size']} px, scene shift {old['config'].get('scene_shift', 0.0)}; "
                         f"use another --out for {list(cfg.cameras)} at {cfg.image_size} px, shift {cfg.scene_shift}")
    t_start = time.perf_counter()
    prev = {t: (old or {}).get("tasks", {}).get(t, {}) for t in cfg.tasks}
    workers = min(len(cfg.tasks), workers if workers >= 0 else cpu_cores())
    if workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            futures = {t: ex.submit(_write_task, str(out), cfg, t, prev[t], progress) for t in cfg.tasks}
            tasks = {t: f.result() for t, f in futures.items()}
    else:
        tasks = {t: _write_task(str(out), cfg, t, prev[t], progress) for t in cfg.tasks}
    summary = {"format_version": FORMAT_VERSION, "scr_ft_version": __version__, "suite": cfg.suite,
               "config": {**asdict(cfg), "tasks": list(cfg.tasks), "cameras": list(cfg.cameras)},
               "tasks": {**(old or {}).get("tasks", {}), **tasks},
               "proprio": suite.proprio_doc,
               "seconds": round((old or {}).get("seconds", 0.0) + time.perf_counter() - t_start, 2)}  # over resumed calls
    write_json_atomic(out / SUMMARY_FILE, summary)
    return summary


def cpu_cores() -> int:
    """Cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _write_task(out: str, cfg: DemoConfig, task: str, prev: dict, progress: bool) -> dict:
    """The demos of one task (finishing what `prev`, its old summary entry, recorded); its summary entry."""
    from .suites import get_suite

    suite = get_suite(cfg.suite)
    schema = demo_schema(cfg.cameras, suite.proprio_dim, suite.action_dim)
    out = Path(out)
    folder = out / task
    have = sorted(folder.glob("episode_*.parquet")) if folder.is_dir() else []
    tried, failed, steps = prev.get("tried", 0), prev.get("failed_seeds", []), prev.get("steps", [])
    kept = len(have)
    tried = max(tried, len(have))  # a killed run wrote episodes but no summary
    next_seed = max([cfg.seed_base + tried, *[_seed_of(p) + 1 for p in have]])
    options = suite.env_options(scene_shift=cfg.scene_shift)
    with suite.make_env(task, cfg.cameras, cfg.image_size, cfg.horizon, **options) as env:
        while kept < cfg.per_task and tried < cfg.max_tries * cfg.per_task:
            seed = next_seed
            next_seed += 1
            tried += 1
            rows: list[dict] = []

            def record(t, proprio, action, rows=rows, seed=seed, index=kept):
                row = {"episode_index": index, "seed": seed, "frame_index": t, "proprio": proprio.tolist(),
                       "state": env.task_state().tolist(), "action": action.astype(np.float32).tolist(),
                       "success": bool(env.success)}
                for cam, img in env.render_all().items():
                    row[f"image_{cam}"] = jpeg_bytes(img)
                rows.append(row)

            res = suite.run_expert(env, seed, on_step=record)
            if not res["success"]:
                failed.append(seed)
                log.warning("%s: expert failed on seed %d", task, seed)
                continue
            write_parquet_atomic(folder / EPISODE_PATTERN.format(index=kept), pa.Table.from_pylist(rows, schema=schema))
            steps.append(res["steps"])
            kept += 1
            if progress:
                print(f"  {task}: {kept}/{cfg.per_task} demos ({tried} tried, {len(failed)} failed)", flush=True)
    if kept < cfg.per_task:
        log.warning("%s: only %d of %d demos after %d tries", task, kept, cfg.per_task, tried)
    return {"episodes": kept, "tried": tried, "failed_seeds": failed, "steps": steps,
            "expert_success_rate": (tried - len(failed)) / max(1, tried)}


def _seed_of(path: Path) -> int:
    return int(pq.read_table(path, columns=["seed"]).column(0)[0].as_py())


@dataclass
class Episode:
    seed: int
    proprio: np.ndarray  # [T, P] (the suite's proprio)
    state: np.ndarray  # [T, k]
    action: np.ndarray  # [T, A]
    success: np.ndarray  # [T]
    jpegs: dict[str, list[bytes]] = field(default_factory=dict)

    def frames(self, camera: str) -> np.ndarray:
        """Decoded RGB uint8 [T, S, S, 3]."""
        return np.stack([jpeg_decode(b) for b in self.jpegs[camera]])


class DemoSet:
    """Read-only view of a demos folder."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.summary = read_summary(self.root)
        self.cameras = tuple(self.summary["config"]["cameras"])
        self.image_size = int(self.summary["config"]["image_size"])
        self.suite = self.summary.get("suite", "franka-kitchen")

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(t for t, v in self.summary["tasks"].items() if v["episodes"] > 0)

    def episode_files(self, task: str) -> list[Path]:
        return sorted((self.root / task).glob("episode_*.parquet"))

    def episodes(self, task: str, cameras: tuple[str, ...] | None = None, limit: int | None = None) -> list[Episode]:
        """Episodes of one task, in file order; images only for `cameras` (default: none)."""
        cams = tuple(cameras or ())
        out = []
        for path in self.episode_files(task)[:limit]:
            cols = ["seed", "proprio", "state", "action", "success", *[f"image_{c}" for c in cams]]
            t = pq.read_table(path, columns=cols).to_pydict()
            out.append(Episode(seed=int(t["seed"][0]), proprio=np.asarray(t["proprio"], np.float32),
                               state=np.asarray(t["state"], np.float32), action=np.asarray(t["action"], np.float32),
                               success=np.asarray(t["success"], bool),
                               jpegs={c: t[f"image_{c}"] for c in cams}))
        return out

    def fingerprint(self) -> str:
        """Changes when any episode file changes (feature-cache key)."""
        import hashlib

        h = hashlib.sha256()
        for task in self.tasks:
            for p in self.episode_files(task):
                st = p.stat()
                h.update(f"{task}/{p.name}:{st.st_size}:{st.st_mtime_ns}".encode())
        return h.hexdigest()[:16]

    def write(self, *args, **kwargs):
        raise TypeError("DemoSet is read-only: write demos with scr_ft.probe.envs.demos.write_demos (scr-ft probe-demos)")
