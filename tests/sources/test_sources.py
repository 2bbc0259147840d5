"""Sampled pixels are the claimed frames: fixture frames encode their own index."""

import fractions

import cv2
import numpy as np
import pytest

from scr_ft.config import load_recipe
from scr_ft.manifest import Manifest
from scr_ft.pipeline import build_dataset
from scr_ft.sample_data import decode_index, epic_row, write_epic_csv, write_video
from tests.conftest import demo_recipe_dict, write_recipe


def _decoded(row) -> int:
    return decode_index(cv2.imdecode(np.frombuffer(row["image"], np.uint8), cv2.IMREAD_COLOR))


@pytest.fixture(scope="module")
def demo_manifest(sample_root, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("demo")
    recipe = load_recipe(write_recipe(tmp / "r.yaml", demo_recipe_dict(sample_root)))
    build_dataset(recipe, tmp / "m", workers=0, progress=False)
    return Manifest(tmp / "m")


def test_every_layout_yields_its_claimed_frames(demo_manifest):
    rows = list(demo_manifest.rows())
    by_source = {}
    for row in rows:
        by_source.setdefault(row["source"], []).append(row)
        assert _decoded(row) == row["media_frame"], row["sample_id"]
        img = cv2.imdecode(np.frombuffer(row["image"], np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (256, 256, 3)
    assert {s: len(r) for s, r in by_source.items()} == {"epic_kitchens_100": 32, "ssv2": 16, "bridge_v2": 12}
    fps = {"ssv2": 12.0, "bridge_v2": 5.0}  # the sample webm's rate; Bridge's raw release is 5 Hz
    for row in by_source["ssv2"] + by_source["bridge_v2"]:  # 0-based clip positions
        assert row["frame_index"] == row["media_frame"] and row["frame_index"] > 0
        assert row["timestamp_s"] == pytest.approx(row["frame_index"] / fps[row["source"]], abs=1e-6)
    tar_rows = [r for r in by_source["epic_kitchens_100"] if r["media_path"].endswith(".tar")]
    assert tar_rows and all(r["frame_index"] == r["media_frame"] for r in tar_rows)
    assert {r["media_path"] for r in by_source["epic_kitchens_100"]} == {
        "P01/videos/P01_01.MP4", "P02/rgb_frames/P02_101.tar", "P03/rgb_frames/P03_03"}


def test_middle_third_and_captions(demo_manifest):
    for row in demo_manifest.rows():
        n = row["clip_num_frames"]
        if row["source"] != "epic_kitchens_100":  # frame_index is the 0-based position in the clip
            assert n // 3 <= row["frame_index"] < n - n // 3
        assert row["sample_id"] == f"{row['source']}:{row['clip_id']}:{row['frame_index']}"
        prefix = "Robot hand " if row["source"] == "bridge_v2" else "Human hand "
        assert row["caption"] == prefix + row["text"]
    bridge = {r["clip_id"].rsplit("/", 1)[-1]: r["text"] for r in demo_manifest.rows() if r["source"] == "bridge_v2"}
    assert bridge["traj1"] == "open the microwave"  # first line of lang.txt only


def test_bridge_images_in_numeric_order(demo_manifest):
    # traj0 has 24 frames: window [8, 16) crosses im_9 -> im_10, where lexicographic order breaks
    rows = [r for r in demo_manifest.rows() if r["clip_id"].endswith("traj0")]
    assert [r["media_frame"] for r in rows] == [r["frame_index"] for r in rows]
    assert any(r["frame_index"] >= 10 for r in rows)


def test_epic_5994_fps_video_is_read_by_time_after_seeking(tmp_path):
    """Annotation frames are on a 60 fps grid; the MP4 runs at 59.94: frame 3001 is video frame 2997."""
    media = tmp_path / "EPIC-KITCHENS"
    write_video(media / "P05" / "videos" / "P05_01.MP4", 3100, fractions.Fraction(60000, 1001), 160, 96)
    write_video(media / "P06" / "videos" / "P06_101.MP4", 400, 50, 160, 96, codec="libx265")
    write_epic_csv(tmp_path / "ann.csv", [
        epic_row("P05_01_0", 3001, 3001, "close tap"),
        epic_row("P05_01_1", 2900, 3090, "dry hands"),
        epic_row("P05_01_2", 40, 80, "open tap"),
        epic_row("P06_101_0", 300, 390, "take knife"),  # HEVC, 50 fps grid at 50 fps
    ])
    recipe = load_recipe(write_recipe(tmp_path / "r.yaml", {"name": "epic", "sources": [
        {"kind": "epic_kitchens_100", "annotations": "ann.csv", "media": "EPIC-KITCHENS", "frames_from": "video"}]}))
    build_dataset(recipe, tmp_path / "m", workers=0, progress=False)
    rows = {r["sample_id"]: r for r in Manifest(tmp_path / "m").rows()}
    assert len(rows) == 1 + 4 + 4 + 4
    single = rows["epic_kitchens_100:P05_01_0:3001"]
    assert single["media_frame"] == 2997 and _decoded(single) == 2997
    assert single["timestamp_s"] == 0.0
    for row in rows.values():
        grid, fps = (50, 50.0) if "P06" in row["clip_id"] else (60, 60000 / 1001)
        assert row["media_frame"] == round((row["frame_index"] - 1) / grid * fps)
        assert _decoded(row) == row["media_frame"], row["sample_id"]


def test_fixture_videos_are_what_they_claim(sample_root):
    """The seek tests mean something only if the MP4 really has B-frames and the WebMs are VP8/VP9."""
    import av

    with av.open(str(sample_root / "EPIC-KITCHENS" / "P01" / "videos" / "P01_01.MP4")) as c:
        stream = c.streams.video[0]
        assert stream.codec_context.name == "h264" and float(stream.average_rate) == pytest.approx(59.94, abs=0.01)
        kinds = {int(frame.pict_type) for frame in c.decode(stream)}
    assert {1, 2, 3} <= kinds  # AVPictureType: I, P and B frames
    codecs = set()
    for webm in (sample_root / "20bn-something-something-v2").glob("*.webm"):
        with av.open(str(webm)) as c:
            codecs.add(c.streams.video[0].codec_context.name)
    assert codecs == {"vp8", "vp9"}


def test_source_json_errors_name_the_file_and_what_it_means(tmp_path):
    import pytest

    from scr_ft.sources.base import SourceError, read_json

    with pytest.raises(SourceError, match=r"demos\.json: missing; write demos with"):
        read_json(str(tmp_path / "demos.json"), "write demos with `scr-ft probe-demos`")
    (tmp_path / "info.json").write_text("{not json")
    with pytest.raises(SourceError, match=r"info\.json: not valid JSON"):
        read_json(str(tmp_path / "info.json"), "not a LeRobot dataset root")
    (tmp_path / "ok.json").write_text('{"a": 1}')
    assert read_json(str(tmp_path / "ok.json"), "") == {"a": 1}


def test_one_list_of_source_kinds():
    from scr_ft.config.recipe import SOURCE_CONFIGS
    from scr_ft.sources import SOURCES

    assert list(SOURCES) == list(SOURCE_CONFIGS) == ["epic_kitchens_100", "ssv2", "bridge_v2", "lerobot", "mcap",
                                                      "probe_demos"]
    assert all(cls.kind == kind for kind, cls in SOURCES.items())


def test_a_kind_is_declared_once_with_its_config_source_and_terms():
    from dataclasses import dataclass

    from scr_ft.config.recipe import SOURCE_CONFIGS, SourceConfig
    from scr_ft.sources import SOURCES
    from scr_ft.sources.base import REGISTERED, Source

    # the class line of each Source names its config (whose kind it takes) and the published terms
    assert SOURCES["epic_kitchens_100"].config is SOURCE_CONFIGS["epic_kitchens_100"]
    assert (SOURCES["epic_kitchens_100"].default_dataset, SOURCES["epic_kitchens_100"].default_license) == \
        ("EPIC-KITCHENS-100", "CC-BY-NC-4.0")
    assert SOURCES["mcap"].default_license is None  # the user's own recordings: their terms are theirs
    # a second declaration of a kind, on either side, fails where it is written
    with pytest.raises(TypeError, match="declared twice"):
        @dataclass(kw_only=True)
        class Again(SourceConfig, kind="ssv2"):
            pass
    with pytest.raises(TypeError, match="two Source classes"):
        class AgainSource(Source, config=SOURCE_CONFIGS["ssv2"]):
            pass
    assert SOURCE_CONFIGS["ssv2"].__name__ == "SSv2Config" and REGISTERED["ssv2"] is SOURCES["ssv2"]
