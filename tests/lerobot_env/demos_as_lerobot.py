"""Run inside the lerobot environment by tests/probe/test_demos_lerobot.py.

    python tests/lerobot_env/demos_as_lerobot.py OUT

1. `scr-ft probe-demos ... --format lerobot` (the commands docs/probes.md shows) for a Meta-World
   and a Franka-Kitchen task: scripted demos, then a LeRobot v3.0 dataset written by lerobot.
2. Reads each back with lerobot's own `LeRobotDataset(repo_id, root=...)`, offline: counts, fps,
   tasks, every row's state and action, and the middle frame of each episode and camera.
3. `scr-ft build-dataset` on each with a `kind: lerobot` source (every camera).
Writes OUT/facts.json and OUT/<name>_read.npz for the calling test, which compares them with the
demos folders in the main environment.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ["HF_HUB_OFFLINE"] = "1"  # nothing may come from the hub

import numpy as np
import yaml
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from scr_ft.commands.main import main as scr_ft

# name -> the commands of docs/probes.md, up to their --out
RUNS = {
    "metaworld": ["probe-demos", "--suite", "metaworld", "--tasks", "drawer-open", "--demos-per-task", "2",
                  "--image-size", "64", "--format", "lerobot", "--out"],
    "kitchen": ["probe-demos", "--suite", "franka-kitchen", "--tasks", "light_on", "--cameras", "left,top",
                "--demos-per-task", "1", "--image-size", "64", "--format", "lerobot", "--out"],
}


def read_back(root: Path, repo_id: str) -> tuple[dict, dict]:
    ds = LeRobotDataset(repo_id, root=root, video_backend="pyav")
    rows = ds.hf_dataset.with_format("numpy")
    arrays = {k: np.asarray(rows[k]) for k in ("observation.state", "action", "episode_index", "frame_index")}
    cameras = [k for k in ds.meta.video_keys]
    lengths = [int(n) for n in np.bincount(arrays["episode_index"])]
    starts = np.cumsum([0, *lengths[:-1]])
    middles = [int(s + n // 2) for s, n in zip(starts, lengths)]
    for cam in cameras:  # lerobot's decoder: float CHW in [0, 1] -> uint8 HWC RGB
        arrays[f"middle/{cam}"] = np.stack([(ds[i][cam].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                                            for i in middles])
    facts = {"fps": ds.fps, "num_episodes": ds.num_episodes, "num_frames": len(ds), "cameras": cameras,
             "robot_type": ds.meta.robot_type, "codebase_version": ds.meta.info["codebase_version"],
             "tasks": [ds[i]["task"] for i in middles], "middles": middles}
    return facts, arrays


def main() -> None:
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    facts = {}
    for name, argv in RUNS.items():
        root = out / name
        assert scr_ft([*argv, str(root), "--quiet"]) == 0, name
        read, arrays = read_back(root, f"local/{name}")
        np.savez(out / f"{name}_read.npz", **arrays)
        recipe = out / f"{name}_recipe.yaml"
        recipe.write_text(yaml.safe_dump({"name": name, "clips_per_shard": 2, "sources": [
            {"kind": "lerobot", "media": str(root), "cameras": read["cameras"], "embodiment": "Robot arm"}]}))
        assert scr_ft(["build-dataset", str(recipe), "--out", str(out / f"{name}_manifest"), "--workers", "0",
                       "--quiet"]) == 0, name
        facts[name] = read
    (out / "facts.json").write_text(json.dumps(facts, indent=1))


if __name__ == "__main__":
    main()
