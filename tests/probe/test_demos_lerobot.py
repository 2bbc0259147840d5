"""`scr-ft probe-demos --format lerobot`: the probe's scripted demos as a LeRobot v3.0 dataset, written
by lerobot and read back by lerobot and by scr-ft's LeRobot source. The round trip runs in the lerobot
environment (tests/lerobot_env/demos_as_lerobot.py) and is checked here against the demos folders."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from scr_ft.demo_format import INSTRUCTIONS
from scr_ft.manifest import Manifest
from scr_ft.probe.envs.demos import DemoSet
from tests.conftest import cli
from tests.lerobot_env import REPO, needs_lerobot_env, run_in_lerobot_env

# name -> (task, episodes, fps, robot_type), as tests/lerobot_env/demos_as_lerobot.py writes them
RUNS = {"metaworld": ("drawer-open", 2, 80, "sawyer"), "kitchen": ("light_on", 1, 12, "franka")}
MAX_MEAN_ERROR = 8.0  # of 255: AV1 (lerobot's CRF 30) over the demos' JPEG frames, at 64 px


def _close(image: np.ndarray, frames: np.ndarray, index: int) -> None:
    """`image` is frame `index` of `frames` (or a neighbour as alike: the arm moves little per step)."""
    errors = np.abs(frames.astype(np.int16) - image.astype(np.int16)).mean(axis=(1, 2, 3))
    assert errors[index] < MAX_MEAN_ERROR and abs(int(errors.argmin()) - index) <= 2, (index, errors.round(1))


@pytest.mark.slow  # the scripted experts, lerobot's AV1 encoder and a build, in the lerobot env's python
@needs_lerobot_env
def test_probe_demos_as_lerobot_round_trip(tmp_path):
    run_in_lerobot_env([REPO / "tests" / "lerobot_env" / "demos_as_lerobot.py", tmp_path])
    facts = json.loads((tmp_path / "facts.json").read_text())
    for name, (task, n_episodes, fps, robot) in RUNS.items():
        demos = DemoSet(tmp_path / f"{name}_demos")  # what --demos-dir kept: the probe's own input
        episodes = demos.episodes(task, cameras=demos.cameras)
        frames = [{c: ep.frames(c) for c in demos.cameras} for ep in episodes]
        read, arrays = facts[name], np.load(tmp_path / f"{name}_read.npz", allow_pickle=False)
        keys = [f"observation.images.{c}" for c in demos.cameras]
        # lerobot's reader: one video feature per camera, every row's state and action exactly, the task text
        assert len(episodes) == n_episodes == read["num_episodes"] and read["cameras"] == keys
        assert (read["codebase_version"], read["fps"], read["robot_type"]) == ("v3.0", fps, robot)
        assert read["num_frames"] == sum(len(ep.action) for ep in episodes)
        assert read["tasks"] == [INSTRUCTIONS[task]] * n_episodes
        np.testing.assert_array_equal(arrays["action"], np.concatenate([ep.action for ep in episodes]))
        np.testing.assert_array_equal(arrays["observation.state"], np.concatenate([ep.proprio for ep in episodes]))
        np.testing.assert_array_equal(arrays["frame_index"], np.concatenate([np.arange(len(ep.action))
                                                                             for ep in episodes]))
        for e, middle in enumerate(read["middles"]):  # dataset-wide row numbers
            for c, key in zip(demos.cameras, keys):
                _close(arrays[f"middle/{key}"][e], frames[e][c], int(arrays["frame_index"][middle]))
        # scr-ft's LeRobot source: one clip per episode and camera, captioned with the task, the right frames
        rows = list(Manifest(tmp_path / f"{name}_manifest").rows())
        assert {r["clip_id"] for r in rows} == {f"episode_{e:06d}/{k}" for e in range(n_episodes) for k in keys}
        for row in rows:
            ep, camera = row["episode_index"], row["stream"].removeprefix("observation.images.")
            assert row["caption"] == f"Robot arm {INSTRUCTIONS[task]}"
            assert row["clip_num_frames"] == len(episodes[ep].action)
            image = cv2.imdecode(np.frombuffer(row["image"], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
            small = cv2.resize(image, (demos.image_size,) * 2, interpolation=cv2.INTER_AREA)
            _close(small, frames[ep][camera], row["frame_index"])


def test_format_lerobot_without_lerobot_names_the_env_and_renders_nothing(tmp_path, capsys):
    try:
        import lerobot  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("lerobot is installed in this environment")
    out = tmp_path / "ds"
    # argv built in two parts: a run that stops at exit 2 must not count as running the documented command
    flags = ["--suite", "metaworld", "--tasks", "drawer-open", "--demos-per-task", "1", "--format", "lerobot"]
    assert cli(["probe-demos", *flags, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--format lerobot" in err and "scripts/setup_lerobot_env.sh" in err
    assert not out.exists() and not (tmp_path / "ds_demos").exists()


def test_demos_dir_and_repo_id_need_format_lerobot(tmp_path, capsys):
    flags = ["--suite", "metaworld", "--tasks", "drawer-open", "--repo-id", "me/demos"]
    assert cli(["probe-demos", *flags, "--out", str(tmp_path / "d")]) == 2
    assert "--format lerobot" in capsys.readouterr().err and not (tmp_path / "d").exists()
