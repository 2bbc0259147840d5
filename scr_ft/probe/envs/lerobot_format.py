"""Probe demos as a LeRobot v3.0 dataset, written by lerobot itself (`scr-ft probe-demos --format lerobot`).

A demos folder (demos.py: Parquet + JPEG, the probe's own input) is copied episode by episode
through `LeRobotDataset.create` -> `add_frame` -> `save_episode` -> `finalize`, offline:

    observation.images.<camera>  video (lerobot's encoder: AV1 in MP4), the demo's decoded JPEG frames
    observation.state            float32 [P]: the suite's proprioception (24 Franka-Kitchen, 4 Meta-World)
    action                       float32 [A]: the expert's action (9; 4)
    task                         the task's instruction (scr_ft.demo_format.INSTRUCTIONS)

fps is the suite's control rate as an integer (LeRobot's writer takes an int: Franka-Kitchen's
12.5 Hz is written as 12, Meta-World's 80 Hz as 80); robot_type is the suite's arm. Episodes are
in task order, each task's in file order. The dataset is built in `<root>.partial` and renamed to
`root` once finalised, so a killed run never leaves a dataset that looks complete.
lerobot lives in its own environment (scripts/setup_lerobot_env.sh): import this there.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

from ...demo_format import INSTRUCTIONS

PARTIAL_SUFFIX = ".partial"


def require_lerobot():
    """Raises: ImportError naming the lerobot environment's setup script."""
    from ...sources.lerobot import _require_lerobot

    return _require_lerobot("scr-ft probe-demos --format lerobot (run it with the lerobot env's scr-ft, "
                            ".venv-lerobot/bin/scr-ft)")


def default_repo_id(root: str | Path) -> str:
    """`local/<folder name>`: the repo id `lerobot-train --dataset.repo_id` is given beside --dataset.root."""
    return f"local/{Path(root).resolve().name}"


def check_target(root: str | Path) -> None:
    """Before anything is rendered. Raises: ValueError when `root` exists (LeRobot creates it)."""
    if Path(root).exists():
        raise ValueError(f"{root}: already exists; a LeRobot dataset is written to a new folder "
                         "(remove it or give another --out; the demos it was made from are kept in --demos-dir)")


def features(cameras: tuple[str, ...], image_size: int, proprio_dim: int, action_dim: int) -> dict:
    """The LeRobot feature spec of a demos folder."""
    spec = {f"observation.images.{c}": {"dtype": "video", "shape": (image_size, image_size, 3),
                                        "names": ["height", "width", "channels"]} for c in cameras}
    spec["observation.state"] = {"dtype": "float32", "shape": (proprio_dim,), "names": None}
    spec["action"] = {"dtype": "float32", "shape": (action_dim,), "names": None}
    return spec


def write_lerobot(demos_root: str | Path, root: str | Path, repo_id: str | None = None,
                  progress: bool = True) -> dict:
    """Write the demos folder `demos_root` as a LeRobot v3.0 dataset at `root`; returns its facts
    (repo_id, fps, episodes and frames per task, seconds).

    Raises:
        ImportError: lerobot is not installed here; ValueError: `root` exists, or a task has no instruction.
    """
    require_lerobot()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from .demos import DemoSet
    from .suites import get_suite

    check_target(root)
    demos = DemoSet(demos_root)
    suite = get_suite(demos.suite)
    unknown = [t for t in demos.tasks if t not in INSTRUCTIONS]
    if unknown:
        raise ValueError(f"{demos_root}: tasks {unknown} have no instruction (scr_ft.demo_format.INSTRUCTIONS)")
    repo_id = repo_id or default_repo_id(root)
    fps = round(suite.control_hz)
    root, t0 = Path(root), time.perf_counter()
    partial = root.with_name(root.name + PARTIAL_SUFFIX)
    shutil.rmtree(partial, ignore_errors=True)  # what a killed run left
    first = demos.episodes(demos.tasks[0], limit=1)[0] if demos.tasks else None
    if first is None:
        raise ValueError(f"{demos_root}: holds no episode")
    ds = LeRobotDataset.create(repo_id, fps=fps, root=partial, robot_type=suite.robot, use_videos=True,
                               features=features(demos.cameras, demos.image_size, first.proprio.shape[1],
                                                 first.action.shape[1]))
    counts: dict[str, dict[str, int]] = {}
    try:
        for task in demos.tasks:
            counts[task] = {"episodes": 0, "frames": 0}
            for ep in demos.episodes(task, cameras=demos.cameras):
                frames = {c: ep.frames(c) for c in demos.cameras}
                for t in range(len(ep.action)):
                    frame = {f"observation.images.{c}": frames[c][t] for c in demos.cameras}
                    frame.update({"observation.state": ep.proprio[t], "action": ep.action[t].astype(np.float32),
                                  "task": INSTRUCTIONS[task]})
                    ds.add_frame(frame)
                ds.save_episode()
                counts[task]["episodes"] += 1
                counts[task]["frames"] += len(ep.action)
                if progress:
                    print(f"  lerobot: {task} episode {counts[task]['episodes']} ({len(ep.action)} frames)", flush=True)
    finally:
        ds.finalize()  # lerobot 0.4: closes the parquet writers (their footers)
    images = partial / "images"  # lerobot's frame staging, emptied once each episode's videos are encoded
    if images.is_dir() and not any(p.is_file() for p in images.rglob("*")):
        shutil.rmtree(images)
    partial.rename(root)
    return {"root": str(root), "repo_id": repo_id, "fps": fps, "tasks": counts,
            "episodes": sum(c["episodes"] for c in counts.values()),
            "frames": sum(c["frames"] for c in counts.values()),
            "seconds": round(time.perf_counter() - t0, 2)}
