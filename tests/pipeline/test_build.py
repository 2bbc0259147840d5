"""build-dataset end to end: bad inputs reported by reason, determinism, resume, timeouts."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from scr_ft.config import load_recipe
from scr_ft.manifest import Manifest
from scr_ft.pipeline import BuildError, build_dataset
from scr_ft.sample_data import EPIC_SAMPLE, epic_row, write_bridge_traj, write_epic_csv
from tests.conftest import demo_recipe_dict, write_recipe

REPO = Path(__file__).resolve().parents[2]


def _recipe(root: Path, tmp: Path, **top):
    return load_recipe(write_recipe(tmp / "recipe.yaml", demo_recipe_dict(root, **top)))


def _rows(path) -> dict[str, str]:
    return {r["sample_id"]: r["image_sha256"] for r in Manifest(path).rows(["sample_id", "image_sha256"])}


def _plant_bad_inputs(root: Path) -> None:
    rows = [epic_row(*r) for r in EPIC_SAMPLE]
    bad = epic_row("P01_01_9", 10, 20, "stir soup")
    bad["start_frame"] = "abc"
    rows += [bad, epic_row("P01_01_8", 300, 200, "close fridge"), epic_row("P09_01_0", 1, 50, "cut onion"),
             epic_row("P08_01_0", 1, 50, "peel potato")]
    write_epic_csv(root / "EPIC_100_train.csv", rows)
    (root / "EPIC-KITCHENS" / "P08" / "videos").mkdir(parents=True)  # a truncated MP4: fails at open
    data = (root / "EPIC-KITCHENS" / "P01" / "videos" / "P01_01.MP4").read_bytes()
    (root / "EPIC-KITCHENS" / "P08" / "videos" / "P08_01.MP4").write_bytes(data[: len(data) // 2])
    webm = (root / "20bn-something-something-v2" / "1001.webm").read_bytes()
    (root / "20bn-something-something-v2" / "2001.webm").write_bytes(webm[: len(webm) // 2])
    labels = json.loads((root / "labels" / "train.json").read_text())
    labels += [{"id": "2001", "label": "dropping pen", "template": "Dropping [something]", "placeholders": ["pen"]},
               {"id": "2002", "label": "lifting box", "template": "Lifting [something]", "placeholders": ["box"]}]
    (root / "labels" / "train.json").write_text(json.dumps(labels))
    traj = root / "bridge" / "raw" / "toykitchen1" / "2023-05-01_10-00-00" / "raw" / "traj_group0" / "traj9"
    write_bridge_traj(traj, 6, "wipe the table")
    for img in (traj / "images0").iterdir():
        data = img.read_bytes()
        img.write_bytes(data[: int(len(data) * 0.8)])  # truncated JPEGs: OpenCV still decodes them, grey-padded


def test_bad_inputs_are_counted_by_reason_and_lose_nothing(sample_copy, tmp_path, capsys):
    _plant_bad_inputs(sample_copy)
    summary = build_dataset(_recipe(sample_copy, tmp_path), tmp_path / "m", workers=2, progress=False)
    per = summary["per_source"]
    assert per["epic_kitchens_100"]["failed"] == {"malformed_row": 1, "invalid_range": 1, "missing_media": 1,
                                                  "unreadable_video": 1}
    assert per["ssv2"]["failed"] == {"truncated_video": 1, "missing_media": 1}
    assert per["bridge_v2"]["failed"] == {"corrupt_image": 1}
    assert per["bridge_v2"]["skipped"] == {"no_language": 1}
    # the good clips are all there
    assert (per["epic_kitchens_100"]["rows"], per["ssv2"]["rows"], per["bridge_v2"]["rows"]) == (32, 16, 12)
    assert summary["total_failed_clips"] == 7
    errors = Manifest(tmp_path / "m").errors().to_pylist()
    details = {}
    for e in errors:
        details.setdefault(e["reason"], []).append(e["detail"])
    missing = " ".join(details["missing_media"])
    assert "P09_01" in missing and "2002.webm" in missing
    assert "EPIC_100_train.csv:10" in details["malformed_row"][0] and "'abc'" in details["malformed_row"][0]
    assert "traj9/images0/im_" in details["corrupt_image"][0]
    assert "decoded" in details["truncated_video"][0] and "2001.webm" in details["truncated_video"][0]
    assert "P08_01.MP4" in details["unreadable_video"][0]


def test_same_rows_for_any_worker_count_and_shard_size(sample_root, tmp_path):
    a = build_dataset(_recipe(sample_root, tmp_path), tmp_path / "a", workers=0, progress=False)
    b = build_dataset(_recipe(sample_root, tmp_path), tmp_path / "b", workers=2, progress=False)
    c = build_dataset(_recipe(sample_root, tmp_path, clips_per_shard=7), tmp_path / "c", workers=1, progress=False)
    assert [s["sha256"] for s in a["shards"]] == [s["sha256"] for s in b["shards"]]
    assert _rows(tmp_path / "a") == _rows(tmp_path / "c")
    assert len(a["shards"]) == 6 and len(c["shards"]) == 3
    build_dataset(_recipe(sample_root, tmp_path, seed=1), tmp_path / "d", workers=0, progress=False)
    assert set(_rows(tmp_path / "d")) != set(_rows(tmp_path / "a"))


def test_max_clips_is_a_stable_seeded_subset(sample_root, tmp_path):
    data = demo_recipe_dict(sample_root)
    recipe = load_recipe(write_recipe(tmp_path / "r.yaml", data), ["sources.0.max_clips=3"])
    small = build_dataset(recipe, tmp_path / "s", workers=0, progress=False)
    assert small["per_source"]["epic_kitchens_100"]["clips"] == 3
    recipe = load_recipe(write_recipe(tmp_path / "r.yaml", data), ["sources.0.max_clips=5"])
    build_dataset(recipe, tmp_path / "l", workers=0, progress=False)
    clips = lambda p: {k.rsplit(":", 1)[0] for k in _rows(p) if k.startswith("epic")}
    assert clips(tmp_path / "s") < clips(tmp_path / "l")


def test_resume_finishes_with_exactly_the_uninterrupted_rows(sample_root, tmp_path):
    recipe = _recipe(sample_root, tmp_path)
    full = build_dataset(recipe, tmp_path / "full", workers=0, progress=False)
    out = tmp_path / "killed"
    build_dataset(recipe, out, workers=0, progress=False)
    # what a kill leaves: no summary, shards without markers, a torn temp file
    (out / "manifest.json").unlink()
    for i in (1, 4):
        (out / "stats" / f"shard-0000{i}.json").unlink()
    (out / "shards" / "shard-00004.parquet").write_bytes(b"torn")
    (out / "shards" / ".shard-00005.parquet.tmp-123").write_bytes(b"partial")
    kept = (out / "shards" / "shard-00000.parquet").stat().st_mtime_ns
    with pytest.raises(BuildError, match="--resume"):
        build_dataset(recipe, out, workers=0, progress=False)
    resumed = build_dataset(recipe, out, workers=2, resume=True, progress=False)
    assert [s["sha256"] for s in resumed["shards"]] == [s["sha256"] for s in full["shards"]]
    assert (out / "shards" / "shard-00000.parquet").stat().st_mtime_ns == kept  # not redone
    changed = _recipe(sample_root, tmp_path, seed=5)
    (out / "manifest.json").unlink()
    with pytest.raises(BuildError, match="recipe differs"):
        build_dataset(changed, out, workers=0, resume=True, progress=False)


def _hanging_traj(root: Path) -> Path:
    # "traj25" sorts between traj2 and traj3: it shares a shard with traj2 at clips_per_shard=2
    traj = root / "bridge" / "raw" / "toykitchen1" / "2023-05-01_10-00-00" / "raw" / "traj_group0" / "traj25"
    (traj / "images0").mkdir(parents=True)
    (traj / "lang.txt").write_text("flip the pot\n")
    for k in range(12):
        os.mkfifo(traj / "images0" / f"im_{k}.jpg")  # opening blocks forever: a hung decoder
    return traj


def test_a_hung_clip_times_out_and_is_retried_later(sample_copy, tmp_path):
    traj = _hanging_traj(sample_copy)
    recipe = _recipe(sample_copy, tmp_path, clip_timeout_s=3.0, clips_per_shard=2)
    summary = build_dataset(recipe, tmp_path / "m", workers=2, progress=False)
    assert summary["per_source"]["bridge_v2"]["failed"] == {"timeout": 1}
    assert summary["per_source"]["bridge_v2"]["rows"] == 12  # its shard-mate traj2 was kept
    shard_of_hung = [e for e in Manifest(tmp_path / "m").errors().to_pylist() if e["reason"] == "timeout"]
    assert shard_of_hung[0]["clip_id"].endswith("traj25")
    shutil.rmtree(traj)
    write_bridge_traj(traj, 12, "flip the pot")
    again = build_dataset(recipe, tmp_path / "m", workers=1, retry_failed=True, progress=False)
    assert again["per_source"]["bridge_v2"]["failed"] == {} and again["per_source"]["bridge_v2"]["rows"] == 16


def test_killed_cli_build_resumes_to_the_same_manifest(sample_copy, tmp_path):
    traj = _hanging_traj(sample_copy)  # shard 7 of 9: the build stalls there, after shards 0-6
    recipe = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_copy, clips_per_shard=2))
    out = tmp_path / "m"
    cmd = [sys.executable, "-m", "scr_ft.cli", "build-dataset", str(recipe), "--out", str(out), "--workers", "1",
           "--quiet"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while len(list(out.glob("stats/*.json"))) < 7 and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert len(list(out.glob("stats/*.json"))) == 7 and not (out / "manifest.json").exists()
    shutil.rmtree(traj)
    write_bridge_traj(traj, 12, "flip the pot")
    assert subprocess.run(cmd + ["--resume"], check=False, capture_output=True).returncode == 0
    reference = build_dataset(load_recipe(recipe), tmp_path / "ref", workers=0, progress=False)
    assert [s["sha256"] for s in Manifest(out).summary["shards"]] == [s["sha256"] for s in reference["shards"]]


def test_manifest_refuses_paths_outside_its_root(sample_root, tmp_path):
    build_dataset(_recipe(sample_root, tmp_path), tmp_path / "m", workers=0, progress=False)
    summary_path = tmp_path / "m" / "manifest.json"
    summary = json.loads(summary_path.read_text())
    summary["shards"][0]["file"] = "../../etc/passwd"
    summary_path.write_text(json.dumps(summary))
    from scr_ft.errors import ManifestError
    with pytest.raises(ManifestError, match="escapes its root"):
        Manifest(tmp_path / "m")
    with pytest.raises(ManifestError, match="no manifest.json"):
        Manifest(tmp_path)


def test_wrong_annotation_file_fails_before_any_work(sample_copy, tmp_path):
    (sample_copy / "EPIC_100_train.csv").write_text("uid,narration_id,video_id\n1,P01_01_0,P01_01\n")
    with pytest.raises(Exception, match="missing columns") as err:
        build_dataset(_recipe(sample_copy, tmp_path), tmp_path / "m", workers=0, progress=False)
    assert "EPIC_100_train.csv" in str(err.value)
    assert not (tmp_path / "m").exists()
