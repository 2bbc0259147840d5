"""LeRobot source: v2.1 read from its files (here), v3.0 written and read by lerobot (its own env).

lerobot pins torch < 2.11 and av < 16, so it lives in .venv-lerobot (scripts/setup_lerobot_env.sh;
SCR_FT_LEROBOT_PYTHON points elsewhere). The v3.0 half runs tests/lerobot_env/build_with_lerobot.py
with that interpreter and checks the manifests it built here; without the env it is skipped.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from scr_ft.config import load_recipe
from scr_ft.manifest import Manifest
from scr_ft.pipeline import BuildError, build_dataset
from scr_ft.sample_data import decode_index, write_video
from tests.conftest import write_recipe
from tests.lerobot_env import REPO, needs_lerobot_env, run_in_lerobot_env

W, H, FPS = 96, 72, 10
MAIN, WRIST = "observation.images.image_0", "observation.images.wrist"
V21_EPISODES = [(24, ["put the carrot in the pot"]), (19, ["wipe the table"]), (15, [])]


def _video_feature() -> dict:
    return {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channel"],
            "info": {"video.fps": float(FPS), "video.height": H, "video.width": W, "video.channels": 3,
                     "video.codec": "av1", "video.pix_fmt": "yuv420p", "video.is_depth_map": False,
                     "has_audio": False}}


def write_v21(root: Path, codec: str = "libsvtav1") -> Path:
    """A LeRobot v2.1 dataset (lerobot 0.3.x layout): one parquet and one MP4 per episode and camera.

    Each episode's videos restart at frame 0; frame p of camera `MAIN` shows index p, of `WRIST` p + 500.
    """
    scalar = {"dtype": "int64", "shape": [1], "names": None}
    info = {
        "codebase_version": "v2.1", "robot_type": "widowx", "total_episodes": len(V21_EPISODES),
        "total_frames": sum(n for n, _ in V21_EPISODES), "total_tasks": 2, "total_videos": 2 * len(V21_EPISODES),
        "total_chunks": 1, "chunks_size": 1000, "fps": FPS, "splits": {"train": f"0:{len(V21_EPISODES)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": {
            WRIST: _video_feature(), MAIN: _video_feature(),  # info.json order: the default camera is WRIST
            "observation.state": {"dtype": "float32", "shape": [7], "names": None},
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": scalar, "episode_index": scalar, "index": scalar, "task_index": scalar,
        },
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    tasks = sorted({t for _, ts in V21_EPISODES for t in ts})
    (root / "meta" / "tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                                       for i, t in enumerate(tasks)))
    episodes, stats, index = [], [], 0
    for ep, (n, ep_tasks) in enumerate(V21_EPISODES):
        episodes.append(json.dumps({"episode_index": ep, "tasks": ep_tasks, "length": n}) + "\n")
        stats.append(json.dumps({"episode_index": ep, "stats": {}}) + "\n")
        table = pa.table({
            "observation.state": [[0.0] * 7 for _ in range(n)],
            "timestamp": pa.array([p / FPS for p in range(n)], pa.float32()),
            "frame_index": list(range(n)), "episode_index": [ep] * n, "index": list(range(index, index + n)),
            "task_index": [tasks.index(ep_tasks[0]) if ep_tasks else 0] * n,
        })
        (root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(table, root / "data" / "chunk-000" / f"episode_{ep:06d}.parquet")
        for key, first in ((MAIN, 0), (WRIST, 500)):
            write_video(root / "videos" / "chunk-000" / key / f"episode_{ep:06d}.mp4", n, FPS, W, H, codec=codec,
                        first_index=first, hue=40 + 30 * ep)
        index += n
    (root / "meta" / "episodes.jsonl").write_text("".join(episodes))
    (root / "meta" / "episodes_stats.jsonl").write_text("".join(stats))
    return root


def _decoded(row) -> int:
    return decode_index(cv2.imdecode(np.frombuffer(row["image"], np.uint8), cv2.IMREAD_COLOR))


def check_v21_manifest(path: Path, cameras: tuple[str, ...] = (MAIN,), embodiment: str = "Robot hand") -> None:
    m = Manifest(path)
    rows, errors = list(m.rows()), m.errors().to_pylist()
    assert [(e["clip_id"], e["reason"]) for e in errors] == [(f"episode_000002/{c}", "no_language") for c in cameras]
    clips = {r["clip_id"] for r in rows}
    assert clips == {f"episode_{ep:06d}/{c}" for ep in (0, 1) for c in cameras}
    for row in rows:
        ep, camera = int(row["clip_id"][8:14]), row["clip_id"].split("/", 1)[1]
        n, text = V21_EPISODES[ep][0], V21_EPISODES[ep][1][0]
        assert row["source"] == "lerobot" and row["stream"] == camera and row["episode_index"] == ep
        assert row["caption"] == f"{embodiment} {text}" and row["clip_num_frames"] == n
        assert row["media_path"] == f"videos/chunk-000/{camera}/episode_{ep:06d}.mp4"
        assert row["media_frame"] == row["frame_index"] and n // 3 <= row["frame_index"] < n - n // 3
        assert _decoded(row) == row["frame_index"] + (500 if camera == WRIST else 0), row["sample_id"]
        assert row["timestamp_s"] == pytest.approx(row["frame_index"] / FPS, abs=1e-5)
        assert row["log_time_ns"] is None and row["media_truncated"] is None


def _build(tmp: Path, media: Path, name: str = "m", **source):
    recipe = load_recipe(write_recipe(tmp / f"{name}.yaml", {"name": name, "clips_per_shard": 2, "sources": [
        {"kind": "lerobot", "media": str(media), **source}]}))
    return build_dataset(recipe, tmp / name, workers=0, progress=False)


def test_v21_dataset_is_read_from_its_files(tmp_path):
    root = write_v21(tmp_path / "bridge_v21")
    _build(tmp_path, root)
    check_v21_manifest(tmp_path / "m", cameras=(WRIST,))  # the first observation.images.* of info.json
    _build(tmp_path, root, "both", cameras=[MAIN, WRIST], embodiment="WidowX arm")
    check_v21_manifest(tmp_path / "both", cameras=(MAIN, WRIST), embodiment="WidowX arm")
    _build(tmp_path, root, "one", episodes=[1])
    assert {r["episode_index"] for r in Manifest(tmp_path / "one").rows()} == {1}


def test_v21_bad_inputs_fail_by_reason(tmp_path):
    root = write_v21(tmp_path / "ds", codec="libx264")
    (root / "videos" / "chunk-000" / MAIN / "episode_000001.mp4").unlink()
    _build(tmp_path, root, cameras=[MAIN])
    errors = {e["clip_id"]: e["reason"] for e in Manifest(tmp_path / "m").errors().to_pylist()}
    assert errors == {f"episode_000001/{MAIN}": "missing_media", f"episode_000002/{MAIN}": "no_language"}
    from scr_ft.pipeline.build import plan_clips
    from scr_ft.sources import SourceError

    bad = load_recipe(write_recipe(tmp_path / "bad.yaml", {"name": "bad", "sources": [
        {"kind": "lerobot", "media": str(root), "cameras": ["observation.images.top"]}]}))
    with pytest.raises(SourceError, match=r"observation.images.top.*video features"):
        plan_clips(bad)


def test_v30_without_lerobot_names_the_extra(tmp_path):
    try:
        import lerobot  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("lerobot is installed in this environment")
    (tmp_path / "ds" / "meta").mkdir(parents=True)
    (tmp_path / "ds" / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v3.0", "fps": 10}))
    with pytest.raises(ImportError, match=r"scr-ft\[lerobot\]"):
        _build(tmp_path, tmp_path / "ds")


@pytest.mark.slow  # a build in lerobot's own environment, in a subprocess
@needs_lerobot_env
def test_datasets_written_by_lerobot_build_in_its_environment(tmp_path):
    v21 = write_v21(tmp_path / "v21")
    out = tmp_path / "out"
    run_in_lerobot_env([REPO / "tests" / "lerobot_env" / "build_with_lerobot.py", out, v21])
    facts = json.loads((out / "facts.json").read_text())
    assert facts["info"]["codebase_version"] == "v3.0" and facts["lerobot_version"].startswith("0.4")
    # lerobot's own reader sees the frames the fixture wrote (the index code = dataset `index`)
    for i, (index, code, _) in facts["lerobot_reads"].items():
        assert int(i) == index == code
    starts = np.cumsum([0] + [n for n, _ in facts["episodes"]])

    m = Manifest(out / "v30_default")
    rows, errors = list(m.rows()), m.errors().to_pylist()
    assert [(e["clip_id"], e["reason"]) for e in errors] == [(f"episode_000002/{MAIN}", "no_language")]
    assert {r["clip_id"] for r in rows} == {f"episode_{ep:06d}/{MAIN}" for ep in (0, 1)} and len(rows) == 8
    for row in rows:
        ep = row["episode_index"]
        n, text = facts["episodes"][ep]
        assert row["caption"] == f"Robot hand {text}" and row["stream"] == MAIN and row["clip_num_frames"] == n
        assert row["media_path"] == f"videos/{MAIN}/chunk-000/file-000.mp4"  # episodes share a file
        assert row["media_frame"] == starts[ep] + row["frame_index"] and _decoded(row) == row["media_frame"]
        assert n // 3 <= row["frame_index"] < n - n // 3
        assert row["timestamp_s"] == pytest.approx(row["frame_index"] / FPS, abs=1e-5)

    both = list(Manifest(out / "v30_both").rows())
    assert {r["clip_id"] for r in both} == {f"episode_000001/{c}" for c in (MAIN, WRIST)}
    for row in both:
        assert row["caption"] == f"Franka arm {facts['episodes'][1][1]}"
        assert _decoded(row) == row["media_frame"] + (1000 if row["stream"] == WRIST else 0)

    assert "cannot read this dataset's metadata offline" in (facts["incomplete_root_error"] or "")
    check_v21_manifest(out / "v21", cameras=(WRIST,))  # the same v2.1 files, decoded by lerobot's pyav reader there


def test_v21_paths_from_info_json_that_leave_the_root_are_refused(tmp_path):
    root = write_v21(tmp_path / "ds", codec="libx264")
    outside = tmp_path / "outside"
    (root / "videos").rename(outside)  # readable there: only the check keeps it out
    info = json.loads((root / "meta" / "info.json").read_text())
    info["video_path"] = "../outside/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    (root / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(BuildError, match="failed path_escape=2"):  # no clip is left: exit 2 (BuildError)
        _build(tmp_path, root, cameras=[MAIN])
    errors = {e["clip_id"]: (e["reason"], e["detail"]) for e in Manifest(tmp_path / "m").errors().to_pylist()}
    assert {k: r for k, (r, _) in errors.items()} == {f"episode_00000{i}/{MAIN}": "path_escape" for i in (0, 1)} | \
        {f"episode_000002/{MAIN}": "no_language"}
    assert "outside the source root" in errors[f"episode_000000/{MAIN}"][1]

    # an absolute data_path template, and videos linked to a folder inside the root (followed)
    (root / "store").mkdir()
    outside.rename(root / "store" / "videos")
    (root / "videos").symlink_to("store/videos")
    info["video_path"] = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    info["data_path"] = str(root / "data" / "chunk-{episode_chunk:03d}" / "episode_{episode_index:06d}.parquet")
    (root / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(BuildError, match="failed path_escape=2"):
        _build(tmp_path, root, "absolute", cameras=[MAIN])
    reasons = {e["clip_id"]: e["reason"] for e in Manifest(tmp_path / "absolute").errors().to_pylist()}
    assert reasons == {f"episode_00000{i}/{MAIN}": "path_escape" for i in (0, 1)} | \
        {f"episode_000002/{MAIN}": "no_language"}
    info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    (root / "meta" / "info.json").write_text(json.dumps(info))
    _build(tmp_path, root, "linked", cameras=[MAIN])
    rows = list(Manifest(tmp_path / "linked").rows())
    assert {r["clip_id"] for r in rows} == {f"episode_00000{i}/{MAIN}" for i in (0, 1)}
    assert all(_decoded(r) == r["frame_index"] for r in rows)


def test_v21_video_path_template_that_does_not_fill_in_fails_naming_info_json(tmp_path):
    from scr_ft.pipeline.build import plan_clips
    from scr_ft.sources import SourceError

    root = write_v21(tmp_path / "ds", codec="libx264")
    info = json.loads((root / "meta" / "info.json").read_text())
    info["video_path"] = "videos/{camera}/episode_{episode_index:06d}.mp4"  # not a v2.1 field name
    (root / "meta" / "info.json").write_text(json.dumps(info))
    recipe = load_recipe(write_recipe(tmp_path / "r.yaml", {"name": "r", "sources": [
        {"kind": "lerobot", "media": str(root)}]}))
    with pytest.raises(SourceError, match=r"meta/info.json: video_path '.*' does not fill in .*KeyError: 'camera'"):
        plan_clips(recipe)
