"""Run inside the lerobot environment: scr-ft probe demos -> a LeRobot v3.0 dataset, with lerobot's writer.

    python tests/lerobot_env/probe_demos_for_policy.py DEMOS_DIR OUT_ROOT REPO_ID

A test fixture for the `scr` policy's tests (tests/policy/test_lerobot_policy.py): every episode of
every task, camera `observation.images.<camera>` (uint8 RGB frames, stored as images, not video:
no encoder needed), `observation.state` = the probe's proprioception, `action`, task = the task name.
"""

from __future__ import annotations

import os
import sys

os.environ["HF_HUB_OFFLINE"] = "1"

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from scr_ft.probe.envs.demos import DemoSet


def main(demos_dir: str, out: str, repo_id: str) -> None:
    demos = DemoSet(demos_dir)
    cams = tuple(demos.summary["config"]["cameras"])
    task0 = demos.tasks[0]
    first = demos.episodes(task0, cameras=cams, limit=1)[0]
    size = first.frames(cams[0]).shape[1]
    features = {f"observation.images.{c}": {"dtype": "image", "shape": (size, size, 3),
                                            "names": ["height", "width", "channels"]} for c in cams}
    features["observation.state"] = {"dtype": "float32", "shape": (first.proprio.shape[1],), "names": None}
    features["action"] = {"dtype": "float32", "shape": (first.action.shape[1],), "names": None}
    ds = LeRobotDataset.create(repo_id, fps=12, features=features, root=out, use_videos=False)
    for task in demos.tasks:
        for ep in demos.episodes(task, cameras=cams):
            frames = {c: ep.frames(c) for c in cams}
            for t in range(len(ep.action)):
                ds.add_frame({**{f"observation.images.{c}": frames[c][t] for c in cams},
                              "observation.state": ep.proprio[t].astype(np.float32),
                              "action": ep.action[t].astype(np.float32), "task": task})
            ds.save_episode()
    ds.finalize()
    print(f"lerobot dataset: {out} ({ds.meta.total_episodes} episodes, {ds.meta.total_frames} frames)")


if __name__ == "__main__":
    main(*sys.argv[1:4])
