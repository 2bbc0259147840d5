"""The video read path: exact frames in any order, no more decoding than the keyframes require,
one open reader per video for a shard's clips, and only sampled frames converted or decoded."""

import fractions

import av
import cv2
import numpy as np
import pytest

from scr_ft.config import load_recipe
from scr_ft.errors import ClipError
from scr_ft.manifest import Manifest
from scr_ft.media import VideoReader
from scr_ft.media import video as video_module
from scr_ft.pipeline import build_dataset
from scr_ft.sample_data import decode_index, epic_row, write_epic_csv, write_video
from scr_ft.sources import epic_kitchens, ssv2
from tests.conftest import write_recipe

NTSC = fractions.Fraction(60000, 1001)
CASES = {  # codec, container, fps, gop
    "h264_bframes_5994": ("libx264", "mp4", NTSC, 30),
    "hevc_50": ("libx265", "mp4", 50, 24),
    "vp8_12": ("libvpx", "webm", 12, None),
    "vp9_12": ("libvpx-vp9", "webm", 12, None),
}


def _keyframes(path) -> list[int]:
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        pts = sorted(p.pts for p in c.demux(s) if p.pts is not None)
        keys = set()
        c.seek(0)
        for p in c.demux(s):
            if p.pts is not None and p.is_keyframe:
                keys.add(p.pts)
    return sorted(i for i, t in enumerate(pts) if t in keys)


@pytest.fixture(scope="module", params=sorted(CASES))
def video(request, tmp_path_factory):
    codec, ext, fps, gop = CASES[request.param]
    path = tmp_path_factory.mktemp(request.param) / f"v.{ext}"
    write_video(path, 150, fps, 128, 96, codec=codec, **({"gop": gop} if gop else {}))
    return path


def test_any_order_reads_are_exact_and_decode_no_more_than_the_keyframes_require(video):
    targets = [140, 3, 77, 78, 79, 10, 149, 0, 60, 61, 33, 77]
    keys = _keyframes(video)
    with VideoReader(str(video)) as reader:
        got = {}
        for t in targets:  # one target per call, out of order, with repeats
            got[t] = decode_index(reader.read_at([t])[t])
        assert got == {t: t for t in targets}
        ascending = sorted(set(targets))
        before = reader.decoded
        frames = reader.read_at(ascending)  # one call: ascending, shared forward passes
        assert {t: decode_index(f) for t, f in frames.items()} == {t: t for t in ascending}
        one_pass = reader.decoded - before
    # the floor: each target costs at most the frames from the latest keyframe at or before it
    floor = sum(t - max(k for k in keys if k <= t) + 1 for t in ascending)
    slack = 4 * len(ascending)  # open-GOP leading frames after a seek
    assert one_pass <= floor + slack, (one_pass, floor, keys)


def test_targets_between_keyframes_are_decoded_forward_not_sought(tmp_path):
    path = tmp_path / "v.mp4"
    write_video(path, 200, NTSC, 128, 96, gop=30)
    keys = _keyframes(path)
    assert len(keys) >= 6
    k = keys[2]
    with VideoReader(str(path)) as reader:
        reader.read_at([k + 2, k + 9, k + 17])  # one GOP: one seek, then forward
        assert reader.seeks == 1 and reader.decoded <= 17 + 1 + 4
        reader.read_at([keys[5] + 1])  # past two keyframes: seek
        assert reader.seeks == 2


@pytest.mark.parametrize("codec, ext", [("libx264", "mp4"), ("libx265", "mp4")])
def test_non_reference_frames_between_targets_are_skipped_and_every_frame_stays_exact(tmp_path, monkeypatch,
                                                                                      codec, ext):
    path = tmp_path / f"v.{ext}"
    write_video(path, 240, NTSC, 128, 96, codec=codec, gop=120)
    targets = [7, 50, 51, 118, 131, 200, 239]
    counts = {}
    for skip in (True, False):
        if not skip:
            monkeypatch.setattr(video_module, "_SKIP_NONREF_CODECS", ())
        with VideoReader(str(path)) as reader:
            frames = reader.read_at(targets)
            assert {t: decode_index(f) for t, f in frames.items()} == {t: t for t in targets}
            counts[skip] = reader.decoded
            assert [decode_index(f) for f in reader.read_all()] == list(range(240))  # decode_all skips nothing
    assert counts[True] < 0.8 * counts[False], counts  # 2 B-frames in 3 are not references
    monkeypatch.undo()
    # a later call asks for frames whose packets went by under NONREF in an earlier one: read again, exact
    with VideoReader(str(path)) as reader:
        reader.read_at([60])
        seeks = reader.seeks
        for t in range(40, 60):
            assert decode_index(reader.read_at([t])[t]) == t
        assert reader.seeks > seeks
        # a target not yet sent to the decoder is decoded forward, not sought
        seeks = reader.seeks
        assert decode_index(reader.read_at([90])[90]) == 90 and reader.seeks == seeks


def test_out_of_range_and_decode_errors_name_the_file(tmp_path):
    path = tmp_path / "v.mp4"
    write_video(path, 40, 30, 64, 48)
    with VideoReader(str(path)) as reader, pytest.raises(ClipError, match=r"v\.mp4: frame 40 outside 0\.\.39"):
        reader.read_at([40])
    with pytest.raises(ClipError) as e:
        VideoReader(str(tmp_path / "none.MP4"))
    assert e.value.reason == "missing_media"
    (tmp_path / "bad.MP4").write_bytes(b"\x00" * 1000)
    with pytest.raises(ClipError) as e:
        VideoReader(str(tmp_path / "bad.MP4"))
    assert e.value.reason == "unreadable_video"


@pytest.fixture
def epic_shard(tmp_path):
    """One 59.94 fps H.264 video with overlapping narrations, all in one shard."""
    media = tmp_path / "EPIC-KITCHENS"
    write_video(media / "P01" / "videos" / "P01_01.MP4", 900, NTSC, 160, 96, gop=30)
    write_video(media / "P02" / "videos" / "P02_01.MP4", 300, NTSC, 160, 96, gop=30, hue=60)
    write_epic_csv(tmp_path / "ann.csv", [
        epic_row("P01_01_0", 100, 400, "open drawer"),
        epic_row("P01_01_1", 150, 350, "take spoon"),  # inside the first
        epic_row("P01_01_2", 380, 600, "close drawer"),  # overlaps the first
        epic_row("P01_01_3", 700, 860, "wash cup"),
        epic_row("P02_01_0", 20, 250, "pour milk"),
    ])
    return tmp_path


def _build(root, clips_per_shard=10):
    recipe = load_recipe(write_recipe(root / "r.yaml", {"name": "epic", "clips_per_shard": clips_per_shard,
                                                        "sources": [{"kind": "epic_kitchens_100",
                                                                     "annotations": "ann.csv",
                                                                     "media": "EPIC-KITCHENS",
                                                                     "frames_from": "video"}]}))
    out = root / f"m{clips_per_shard}"
    build_dataset(recipe, out, workers=0, progress=False, overwrite=True)
    return list(Manifest(out).rows())


def test_a_shard_opens_each_video_once_and_reads_exact_frames(epic_shard, monkeypatch):
    opened = []
    real = epic_kitchens.VideoReader

    class Counting(real):
        def __init__(self, path, *a, **k):
            opened.append(path)
            super().__init__(path, *a, **k)

    monkeypatch.setattr(epic_kitchens, "VideoReader", Counting)
    rows = _build(epic_shard)
    assert len(rows) == 5 * 4
    assert sorted(p.rsplit("/", 1)[-1] for p in opened) == ["P01_01.MP4", "P02_01.MP4"]
    for row in rows:
        assert row["media_frame"] == round((row["frame_index"] - 1) / 60 * float(NTSC))
        img = cv2.imdecode(np.frombuffer(row["image"], np.uint8), cv2.IMREAD_COLOR)
        assert decode_index(img) == row["media_frame"], row["sample_id"]


def test_shared_reads_equal_one_clip_per_shard(epic_shard):
    shared = {r["sample_id"]: r["image_sha256"] for r in _build(epic_shard, clips_per_shard=10)}
    alone = {r["sample_id"]: r["image_sha256"] for r in _build(epic_shard, clips_per_shard=1)}
    assert shared == alone and len(shared) == 20


def _planned_source(root, order):
    from scr_ft.config.recipe import parse_recipe
    from scr_ft.pipeline.shard import positions_chooser

    recipe = parse_recipe({"name": "t", "sources": [{"kind": "epic_kitchens_100", "annotations": "ann.csv",
                                                     "media": "EPIC-KITCHENS", "frames_from": "video"}]},
                          "<t>", root)
    cfg = recipe.sources[0]
    source = epic_kitchens.EpicKitchensSource(cfg)
    clips = {c.clip_id: c for c in source.list_clips()}
    entries = [(clips[i], positions_chooser(recipe, cfg, clips[i])) for i in order]
    source.plan(entries)
    return source, entries


def test_out_of_order_clips_are_decoded_in_one_ascending_pass(epic_shard):
    order = ["P01_01_3", "P01_01_0", "P01_01_2", "P01_01_1"]  # latest first
    source, entries = _planned_source(epic_shard, order)
    got = {}
    for clip, choose in entries:
        for f in source.read_frames(clip, choose):
            got[(clip.clip_id, f.media_frame)] = decode_index(f.image_bgr)
    assert len(got) == 16 and all(k[1] == v for k, v in got.items())
    reader = source._video.reader
    # every target decoded at most once: reading the latest clip first decoded the others' frames too
    in_order, in_order_entries = _planned_source(epic_shard, sorted(order))
    for clip, choose in in_order_entries:
        in_order.read_frames(clip, choose)
    assert reader.decoded == in_order._video.reader.decoded
    assert not source._video.cache and not source._video.pending  # nothing left behind


def test_unplanned_reads_still_work(epic_shard):
    source, _ = _planned_source(epic_shard, [])
    clip = next(iter(source.list_clips()))
    frames = source.read_frames(clip, lambda n: [n // 2, n // 3])
    assert [decode_index(f.image_bgr) for f in frames] == [f.media_frame for f in frames]


def test_ssv2_converts_only_the_sampled_frames(sample_root, tmp_path, monkeypatch):
    converted = []
    real = ssv2.to_bgr
    monkeypatch.setattr(ssv2, "to_bgr", lambda f: converted.append(f.pts) or real(f))
    recipe = load_recipe(write_recipe(tmp_path / "r.yaml", {"name": "s", "sources": [
        {"kind": "ssv2", "annotations": str(sample_root / "labels" / "train.json"),
         "media": str(sample_root / "20bn-something-something-v2")}]}))
    summary = build_dataset(recipe, tmp_path / "m", workers=0, progress=False)
    assert summary["total_rows"] > 0 and len(converted) == summary["total_rows"]


def test_bridge_decodes_only_the_sampled_jpegs(sample_root, tmp_path, monkeypatch):
    from scr_ft.media import image

    decoded = []  # every JPEG decode of the build (bridge reads a clip's frames with read_image_files)
    real = image.decode_image
    monkeypatch.setattr(image, "decode_image", lambda raw, path, *a, **k: decoded.append(path) or real(raw, path, *a, **k))
    recipe = load_recipe(write_recipe(tmp_path / "r.yaml", {"name": "b", "sources": [
        {"kind": "bridge_v2", "media": str(sample_root / "bridge" / "raw")}]}))
    summary = build_dataset(recipe, tmp_path / "m", workers=0, progress=False)
    rows = list(Manifest(tmp_path / "m").rows())
    assert summary["total_rows"] == len(rows) > 0 and len(decoded) == len(rows)
    frames_on_disk = sum(1 for p in (sample_root / "bridge" / "raw").rglob("images0/im_*.jpg"))
    assert len(decoded) < frames_on_disk


def test_square_from_yuv_planes_matches_converting_the_whole_frame(tmp_path):
    from scr_ft.media import resize_center_crop, square_bgr, to_bgr

    path = tmp_path / "wide.mp4"
    write_video(path, 12, 30, 320, 180, first_index=500)
    with av.open(str(path)) as c:
        frames = list(c.decode(video=0))
    for i, frame in enumerate(frames):
        for size in (64, 256, 63):  # down, up, and odd (falls back to converting first)
            fast, slow = square_bgr(frame, size), resize_center_crop(to_bgr(frame), size)
            assert fast.shape == slow.shape == (size, size, 3)
            assert np.abs(fast.astype(int) - slow.astype(int)).mean() < 3
            assert decode_index(fast) == 500 + i


def test_a_later_clips_bad_frame_does_not_fail_the_clip_reading_ahead(epic_shard, monkeypatch):
    source, entries = _planned_source(epic_shard, ["P01_01_0", "P01_01_1"])
    video = source._shared_video(str(epic_shard / "EPIC-KITCHENS" / "P01" / "videos" / "P01_01.MP4"), "P01_01")
    first = next(iter(entries))[0]
    own = set(epic_kitchens._video_targets(first, entries[0][1], video.reader.fps))
    ahead = min(t for t in video.pending if t not in own and t < max(own))
    real = video.reader.frames_at

    calls = []

    def failing(indices):
        calls.append(list(indices))
        if ahead in indices:
            raise ClipError("decode_failed", f"frame {ahead}")
        return real(indices)

    monkeypatch.setattr(video.reader, "frames_at", failing)
    frames = source.read_frames(*entries[0])
    assert source._video is video and len(calls) == 2 and ahead in calls[0] and ahead not in calls[1]
    assert [decode_index(f.image_bgr) for f in frames] == [f.media_frame for f in frames]
