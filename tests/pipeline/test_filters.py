"""Recipe filters: validation, seeded in-window replacement, skipped clips, counts, rejected thumbnails."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from scr_ft.config import load_recipe
from scr_ft.errors import RecipeError
from scr_ft.manifest import Manifest
from scr_ft.media.quality import frame_quality, hamming
from scr_ft.pipeline import build_dataset
from scr_ft.sample_data import EPIC_SAMPLE
from scr_ft.sampling import clip_rng, replacement_order, sample_positions, window_bounds
from tests.conftest import cli, demo_recipe_dict, write_recipe

# On the sample clips: EPIC frames score 550-1270 (variance of the Laplacian), SS-v2 and Bridge 150-450.
EPIC_BLUR = 800


def _recipe(root: Path, tmp: Path, filters: dict | None = None, **top):
    data = demo_recipe_dict(root, **top)
    if filters is not None:
        data["filters"] = filters
    return load_recipe(write_recipe(tmp / "recipe.yaml", data))


def _rows(path) -> list[dict]:
    return list(Manifest(path).rows(["sample_id", "source", "clip_id", "frame_index", "clip_num_frames",
                                     "laplacian_var", "mean_luma", "phash", "duplicate_of"]))


def test_filters_are_validated_naming_the_key(sample_root, tmp_path):
    bad = {"blur": {"min_laplacian_var": -1}, "exposure": {"min_mean": 200, "max_mean": 100},
           "near_duplicates": {"phash_hamming": 40, "scope": "everywhere"}, "caption": {"min_words": "two"},
           "sharpness": {}}
    with pytest.raises(RecipeError) as e:
        _recipe(sample_root, tmp_path, bad)
    text = str(e.value)
    for key in ("filters.blur.min_laplacian_var: must be >= 0", "filters.exposure: need 0 <= min_mean < max_mean",
                "filters.near_duplicates.scope: must be one of", "filters.caption.min_words: expected an integer",
                "filters.sharpness: unknown key"):
        assert key in text, text
    with pytest.raises(RecipeError, match="filters.near_duplicates.phash_hamming: required key is missing"):
        _recipe(sample_root, tmp_path, {"near_duplicates": {"scope": "clip"}})
    recipe = _recipe(sample_root, tmp_path)  # off by default
    assert recipe.filters.blur is None and not recipe.filters.frame_filters_on()


def test_filters_that_pass_everything_change_nothing(sample_root, tmp_path):
    plain = build_dataset(_recipe(sample_root, tmp_path), tmp_path / "a", workers=0, progress=False)
    lax = {"blur": {"min_laplacian_var": 0}, "exposure": {"min_mean": 0, "max_mean": 255},
           "near_duplicates": {"phash_hamming": 0, "scope": "clip"}}
    filtered = build_dataset(_recipe(sample_root, tmp_path, lax), tmp_path / "b", workers=0, progress=False)
    assert [s["sha256"] for s in plain["shards"]] == [s["sha256"] for s in filtered["shards"]]
    rows = _rows(tmp_path / "a")
    assert all(r["duplicate_of"] is None for r in rows)
    # the stored measures are those of the frame before JPEG: the decoded JPEG measures nearly the same
    # (measured on the sample: luma within 0.06, Laplacian variance within 2.3 %, phash within 4 bits)
    images = [r["image"] for r in Manifest(tmp_path / "a").rows(["image"])]
    for row, jpeg in zip(rows, images, strict=True):
        again = frame_quality(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR))
        assert abs(again.mean_luma - row["mean_luma"]) < 0.5, row["sample_id"]
        assert again.laplacian_var == pytest.approx(row["laplacian_var"], rel=0.1), row["sample_id"]
        assert hamming(again.phash, row["phash"]) <= 6, row["sample_id"]


def test_stored_scores_are_the_scores_of_the_stored_frame(sample_root, tmp_path):
    build_dataset(_recipe(sample_root, tmp_path), tmp_path / "m", workers=0, progress=False)
    import cv2

    row = Manifest(tmp_path / "m").read_shard(0).to_pylist()[0]
    assert row["width"] == 256
    q = frame_quality(cv2.imdecode(np.frombuffer(row["image"], np.uint8), cv2.IMREAD_COLOR))
    # measured before JPEG encoding: the decoded JPEG scores close, not equal
    assert abs(q.mean_luma - row["mean_luma"]) < 1.0
    assert abs(q.laplacian_var - row["laplacian_var"]) < 0.2 * row["laplacian_var"]
    assert hamming(q.phash, row["phash"]) <= 4
    import imagehash
    from PIL import Image

    grey = Image.fromarray(cv2.cvtColor(cv2.imdecode(np.frombuffer(row["image"], np.uint8), 1), cv2.COLOR_BGR2GRAY))
    assert imagehash.phash(grey) - imagehash.hex_to_hash(f"{row['phash']:016x}") <= 4


def test_rejected_frames_are_replaced_inside_the_window_deterministically(sample_root, tmp_path):
    filters = {"blur": {"min_laplacian_var": EPIC_BLUR}}
    a = build_dataset(_recipe(sample_root, tmp_path, filters), tmp_path / "a", workers=0, progress=False)
    build_dataset(_recipe(sample_root, tmp_path, filters, clips_per_shard=5), tmp_path / "b", workers=2,
                  progress=False)
    rows_a, rows_b = _rows(tmp_path / "a"), _rows(tmp_path / "b")
    assert sorted(r["sample_id"] for r in rows_a) == sorted(r["sample_id"] for r in rows_b)
    epic = a["per_source"]["epic_kitchens_100"]
    assert epic["rejected_frames"]["blur"] > 0 and epic["replacement_frames"] > 0
    assert all(r["laplacian_var"] >= EPIC_BLUR for r in rows_a)
    # the plain build's frames that pass are kept; replacements come from the same middle third
    plain = build_dataset(_recipe(sample_root, tmp_path), tmp_path / "p", workers=0, progress=False)
    assert plain["total_rows"] == 60
    plain_rows = {r["sample_id"]: r for r in _rows(tmp_path / "p")}
    kept = {sid for sid, r in plain_rows.items() if r["source"] == "epic_kitchens_100"
            and r["laplacian_var"] >= EPIC_BLUR}
    epic_rows = [r for r in rows_a if r["source"] == "epic_kitchens_100"]
    assert kept <= {r["sample_id"] for r in epic_rows}
    starts = {clip_id: start for clip_id, start, _, _ in EPIC_SAMPLE}
    for r in epic_rows:
        lo, hi = window_bounds(r["clip_num_frames"], "middle_third", 4)
        assert lo <= r["frame_index"] - starts[r["clip_id"]] < hi, r
    # frames per clip stay 4 wherever the window has enough passing frames
    per_clip = {}
    for r in epic_rows:
        per_clip[r["clip_id"]] = per_clip.get(r["clip_id"], 0) + 1
    assert sum(n == 4 for n in per_clip.values()) >= len(per_clip) - 2, per_clip


def test_replacement_order_is_the_rest_of_the_window_seeded():
    rng = clip_rng(0, "ssv2", "7")
    first = sample_positions(30, 4, rng)
    order = replacement_order(window_bounds(30, "middle_third", 4), first, clip_rng(0, "ssv2", "7", "replacements"))
    assert sorted(order + first) == list(range(10, 20))
    again = replacement_order((10, 20), first, clip_rng(0, "ssv2", "7", "replacements"))
    other = replacement_order((10, 20), first, clip_rng(1, "ssv2", "7", "replacements"))
    assert order == again and order != other


def test_clip_without_a_passing_frame_is_skipped_with_the_filters_reason(sample_root, tmp_path, capsys):
    filters = {"blur": {"min_laplacian_var": EPIC_BLUR}, "caption": {"min_words": 3}, "max_frames_tried": 8}
    summary = build_dataset(_recipe(sample_root, tmp_path, filters), tmp_path / "m", workers=2, progress=False)
    per = summary["per_source"]
    assert per["ssv2"]["rows"] == 0 and per["bridge_v2"]["rows"] == 0
    assert per["ssv2"]["skipped"]["blur"] + per["ssv2"]["skipped"]["caption"] == 4
    assert per["bridge_v2"]["skipped"] == {"blur": 3, "no_language": 1}
    assert per["epic_kitchens_100"]["skipped"]["caption"] >= 1  # "open fridge": two words
    errors = Manifest(tmp_path / "m").errors().to_pylist()
    blur = next(e for e in errors if e["reason"] == "blur" and e["source"] == "bridge_v2")
    assert blur["status"] == "skipped" and "none of the" in blur["detail"] and "blur=" in blur["detail"]
    caption = next(e for e in errors if e["reason"] == "caption")
    assert "min_words is 3" in caption["detail"]
    # max_frames_tried bounds the decoding per clip
    assert per["ssv2"]["rejected_frames"]["blur"] <= 8 * 4
    rejected = Manifest(tmp_path / "m").rejected()
    assert rejected.num_rows > 0 and set(rejected.column("reason").to_pylist()) == {"blur"}
    # inspect shows the counts and draws the rejected frames without decoding any video
    assert cli(["inspect", str(tmp_path / "m"), "--rejected", "--out", str(tmp_path / "insp")]) == 0
    out = capsys.readouterr().out
    assert "filters: rejected frames blur=" in out and "rejected frames (" in out
    import cv2

    sheet = cv2.imread(str(tmp_path / "insp" / "rejected.png"))
    assert sheet is not None and sheet.shape[1] == 6 * 128 and sheet.std() > 10


def test_near_duplicates_within_a_clip_are_replaced(sample_root, tmp_path):
    bits = 8
    summary = build_dataset(_recipe(sample_root, tmp_path, {"near_duplicates": {"phash_hamming": bits}}),
                            tmp_path / "m", workers=0, progress=False)
    rows = _rows(tmp_path / "m")
    by_clip = {}
    for r in rows:
        by_clip.setdefault((r["source"], r["clip_id"]), []).append(r["phash"])
    for hashes in by_clip.values():
        assert all(hamming(a, b) > bits for i, a in enumerate(hashes) for b in hashes[i + 1:])
    rejected = sum(c["rejected_frames"].get("near_duplicates", 0) for c in summary["per_source"].values())
    assert rejected > 0
    assert all(r["duplicate_of"] is None for r in rows)  # scope clip: replaced, never marked
