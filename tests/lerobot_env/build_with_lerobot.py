"""Run inside the lerobot environment (.venv-lerobot) by tests/sources/test_lerobot_source.py.

    python tests/lerobot_env/build_with_lerobot.py OUT [V21_ROOT]

1. Writes a v3.0 dataset with lerobot itself (LeRobotDataset.create -> add_frame -> save_episode
   -> finalize), offline; camera frames come from scr_ft.sample_data.make_frame and carry the
   dataset-wide frame index (the `index` column), the wrist camera that index + 1000.
2. Runs scr-ft build-dataset (this checkout, installed into the env) on it, and on V21_ROOT (a
   hand-written v2.1 dataset) if given, through lerobot's pyav decoder.
3. Reads a few frames back through LeRobotDataset(..., video_backend="pyav") as a cross-check.
Writes OUT/facts.json for the calling test, which checks the manifests with its own reader.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

os.environ["HF_HUB_OFFLINE"] = "1"  # nothing may come from the hub

import lerobot
import numpy as np
import yaml
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from scr_ft.config import load_recipe
from scr_ft.pipeline import build_dataset
from scr_ft.sample_data import decode_index, make_frame
from scr_ft.sources import SourceError

W, H, FPS = 96, 72, 10
EPISODES = [(24, "put the cup in the sink"), (31, "open the top drawer"), (18, "")]  # (frames, task)
MAIN, WRIST = "observation.images.image_0", "observation.images.wrist"


def write_v30(root: Path) -> dict:
    features = {
        MAIN: {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        WRIST: {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["dx", "dy"]},
    }
    ds = LeRobotDataset.create("scr-ft/test_v30", fps=FPS, features=features, root=root, use_videos=True)
    index = 0
    for frames, task in EPISODES:
        for _ in range(frames):
            ds.add_frame({
                MAIN: make_frame(index, W, H, hue=20)[..., ::-1].copy(),  # lerobot takes RGB
                WRIST: make_frame(index + 1000, W, H, hue=70)[..., ::-1].copy(),
                "observation.state": np.array([index, 0], np.float32),
                "action": np.zeros(2, np.float32),
                "task": task or " ",  # lerobot needs a task string: a blank one stands for "no language"
            })
            index += 1
        ds.save_episode()
    ds.finalize()
    return {"codec": ds.meta.info["features"][MAIN].get("info", {}).get("video.codec")}


def build(name: str, media: Path, out: Path, **source) -> None:
    recipe_path = out / f"{name}.yaml"
    recipe_path.write_text(yaml.safe_dump({"name": name, "clips_per_shard": 2, "sources": [
        {"kind": "lerobot", "media": str(media), **source}]}))
    build_dataset(load_recipe(recipe_path), out / name, workers=0, progress=False)


def main() -> None:
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    facts = {"lerobot_version": lerobot.__version__, "episodes": EPISODES}
    v30 = out / "v30"
    facts.update(write_v30(v30))
    facts["info"] = json.loads((v30 / "meta" / "info.json").read_text())
    build("v30_default", v30, out)
    build("v30_both", v30, out, cameras=[MAIN, WRIST], episodes=[1, 2], embodiment="Franka arm")
    # lerobot's own reader agrees with what the source decoded
    ds = LeRobotDataset("scr-ft/test_v30", root=v30, video_backend="pyav")
    facts["lerobot_reads"] = {}
    for i in (0, 30, len(ds) - 1):
        item = ds[i]
        img = (item[MAIN].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)[..., ::-1]
        facts["lerobot_reads"][str(i)] = [int(item["index"]), decode_index(img), int(item["episode_index"])]
    # an incomplete root must fail naming the problem, never fall back to the hub
    broken = out / "v30_incomplete"
    shutil.copytree(v30, broken)
    (broken / "meta" / "tasks.parquet").unlink()
    try:
        build("broken", broken, out)
        facts["incomplete_root_error"] = None
    except SourceError as e:
        facts["incomplete_root_error"] = str(e)
    if len(sys.argv) > 2:
        build("v21", Path(sys.argv[2]), out)
    (out / "facts.json").write_text(json.dumps(facts, indent=1))


if __name__ == "__main__":
    main()
