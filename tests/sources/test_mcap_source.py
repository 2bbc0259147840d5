"""MCAP source: recordings written with the mcap writers (no ROS), frames that encode their index."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

_NEEDS = "pip install 'scr-ft[mcap]' foxglove-schemas-protobuf (both in the dev extra)"
pytest.importorskip("mcap_ros2.writer", reason=_NEEDS)
pytest.importorskip("mcap_protobuf.writer", reason=_NEEDS)
pytest.importorskip("foxglove_schemas_protobuf.CompressedImage_pb2", reason=_NEEDS)

from scr_ft.config import load_recipe
from scr_ft.errors import RecipeError
from scr_ft.manifest import Manifest
from scr_ft.media import encode_jpeg
from scr_ft.pipeline import BuildError, build_dataset
from scr_ft.sample_data import decode_index, make_frame
from tests.conftest import write_recipe

T0 = 1_700_000_000_000_000_000  # log times are UNIX ns
W, H = 160, 120
TOPIC = "/camera/color/image_raw/compressed"

_TIME = """builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec"""
_HEADER = "std_msgs/Header header\n"
_SEP = "\n================================================================================\nMSG: std_msgs/Header\n"
COMPRESSED_DEF = _HEADER + "string format\nuint8[] data" + _SEP + _TIME
IMAGE_DEF = (_HEADER + "uint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data"
             + _SEP + _TIME)


def frame_times(n: int, hz: float = 10.0) -> list[int]:
    """Log times with jitter, as a real camera driver delivers them."""
    rng = np.random.default_rng(n)
    return [T0 + int(i * 1e9 / hz) + int(rng.integers(0, 20_000_000)) for i in range(n)]


def _header(t: int) -> dict:
    return {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "camera"}


def write_ros2(path: Path, n: int, kind: str = "compressed", encoding: str = "rgb8", topic: str = TOPIC,
               language: list[tuple[int, str]] = (), metadata: dict | None = None, chunk_size: int = 8192,
               image_format: str = "jpeg", damaged: frozenset[int] = frozenset()) -> list[int]:
    """A ROS 2 bag with n image messages (message k shows index k) plus a distractor topic.
    `image_format`: jpeg or png (compressed); `damaged`: messages whose PNG has a wrong IDAT CRC."""
    from mcap_ros2.writer import Writer

    times = frame_times(n)
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size)
        image = w.register_msgdef("sensor_msgs/msg/CompressedImage" if kind == "compressed" else "sensor_msgs/msg/Image",
                                  COMPRESSED_DEF if kind == "compressed" else IMAGE_DEF)
        other = w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED_DEF)
        string = w.register_msgdef("std_msgs/msg/String", "string data")
        events = [(t, "image", k) for k, t in enumerate(times)]
        events += [(t + 3_000_000, "other", k) for k, t in enumerate(times)]  # another camera, other pixels
        events += [(t, "lang", text) for t, text in language]
        for t, what, value in sorted(events, key=lambda e: e[0]):
            if what == "image" and kind == "compressed":
                data = encode_jpeg(make_frame(value, W, H, hue=30), 90) if image_format == "jpeg" else \
                    png_bytes(make_frame(value, W, H, hue=30), bad_crc=value in damaged)
                w.write_message(topic, image, {"header": _header(t), "format": image_format, "data": data},
                                log_time=t)
            elif what == "image":
                w.write_message(topic, image, {"header": _header(t), **raw_fields(make_frame(value, W, H, hue=30), encoding)},
                                log_time=t)
            elif what == "other":
                jpeg = encode_jpeg(make_frame(1000 + value, W, H, hue=90), 90)
                w.write_message("/camera/side/compressed", other, {"header": _header(t), "format": "jpeg", "data": jpeg},
                                log_time=t)
            else:
                w.write_message("/instruction", string, {"data": value}, log_time=t)
        for name, data in (metadata or {}).items():
            w.add_metadata(name, data)
        w.finish()
    return times


def png_bytes(bgr: np.ndarray, bad_crc: bool = False) -> bytes:
    """A PNG of `bgr`; `bad_crc`: its first IDAT chunk's CRC wrong (a bit flipped on the way)."""
    data = bytearray(cv2.imencode(".png", bgr)[1].tobytes())
    if bad_crc:
        at = data.index(b"IDAT") - 4
        length = int.from_bytes(data[at:at + 4], "big")
        data[at + 8 + length] ^= 0xFF  # first byte of the CRC that follows the chunk data
    return bytes(data)


def raw_fields(bgr: np.ndarray, encoding: str) -> dict:
    pad = 8  # rows padded beyond width * channels: the reader must honour `step`
    if encoding == "rgb8":
        pixels = bgr[..., ::-1]
    elif encoding == "bgra8":
        pixels = np.concatenate([bgr, np.full(bgr.shape[:2] + (1,), 255, np.uint8)], axis=2)
    elif encoding == "mono8":
        pixels = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)[..., None]
    else:  # e.g. 16UC1 depth: not an image the source reads
        pixels = np.zeros(bgr.shape[:2] + (2,), np.uint8)
    h, w, c = pixels.shape
    rows = np.zeros((h, w * c + pad), np.uint8)
    rows[:, : w * c] = pixels.reshape(h, w * c)
    return {"height": h, "width": w, "encoding": encoding, "is_bigendian": 0, "step": w * c + pad,
            "data": rows.tobytes()}


def write_foxglove_json(path: Path, n: int, schema_name: str = "foxglove.CompressedImage") -> list[int]:
    from mcap.writer import Writer

    times = frame_times(n)
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=8192)
        w.start(profile="", library="test")
        schema = w.register_schema(schema_name, "jsonschema", json.dumps({"type": "object"}).encode())
        channel = w.register_channel(TOPIC, "json", schema)
        for k, t in enumerate(times):
            jpeg = encode_jpeg(make_frame(k, W, H, hue=60), 90)
            msg = {"timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "frame_id": "cam",
                   "data": base64.b64encode(jpeg).decode(), "format": "jpeg"}
            w.add_message(channel, log_time=t, data=json.dumps(msg).encode(), publish_time=t)
        w.finish()
    return times


def write_foxglove_protobuf(path: Path, n: int) -> list[int]:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap_protobuf.writer import Writer

    times = frame_times(n)
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=8192)
        for k, t in enumerate(times):
            msg = CompressedImage(frame_id="cam", format="jpeg", data=encode_jpeg(make_frame(k, W, H, hue=120), 90))
            msg.timestamp.FromNanoseconds(t)
            w.write_message(TOPIC, msg, log_time=t, publish_time=t)
        w.finish()
    return times


def _build(tmp: Path, sources: list[dict], name: str = "mcap", **top):
    recipe = load_recipe(write_recipe(tmp / f"{name}.yaml", {"name": name, "clips_per_shard": 4, **top,
                                                             "sources": sources}))
    try:
        summary = build_dataset(recipe, tmp / name, workers=0, progress=False)
    except BuildError as e:  # every clip failed: the build says so, manifest.json and errors/ hold why
        assert "clips failed or were skipped" in str(e)
        summary = None
    m = Manifest(tmp / name)
    return summary or m.summary, list(m.rows()), m.errors().to_pylist()


def _decoded(row) -> int:
    return decode_index(cv2.imdecode(np.frombuffer(row["image"], np.uint8), cv2.IMREAD_COLOR))


def test_every_encoding_yields_the_claimed_frames(tmp_path):
    files = {
        "ros2_compressed.mcap": lambda p: write_ros2(p, 40),
        "ros2_rgb8.mcap": lambda p: write_ros2(p, 33, kind="raw", encoding="rgb8", topic="/camera/image_raw"),
        "ros2_bgra8.mcap": lambda p: write_ros2(p, 21, kind="raw", encoding="bgra8", topic="/camera/image_raw"),
        "ros2_mono8.mcap": lambda p: write_ros2(p, 25, kind="raw", encoding="mono8", topic="/camera/image_raw"),
        "foxglove_json.mcap": lambda p: write_foxglove_json(p, 30),
        "foxglove_protobuf.mcap": lambda p: write_foxglove_protobuf(p, 36),
    }
    times, sources = {}, []
    for name, write in files.items():
        (tmp_path / "logs").mkdir(exist_ok=True)
        times[name] = write(tmp_path / "logs" / name)
        topic = "/camera/image_raw" if "raw" in name or "8" in name else TOPIC
        sources.append({"kind": "mcap", "media": f"logs/{name}", "image_topic": topic, "text": f"sort {name}"})
    summary, rows, errors = _build(tmp_path, sources)
    assert errors == []
    by_file = {}
    for row in rows:
        by_file.setdefault(row["media_path"], []).append(row)
    assert sorted(by_file) == sorted(files) and all(len(r) == 4 for r in by_file.values())
    for name, file_rows in by_file.items():
        n, t = len(times[name]), times[name]
        for row in file_rows:
            assert row["source"] == "mcap" and row["clip_id"] == name
            assert _decoded(row) == row["media_frame"] == row["frame_index"], (name, row["sample_id"])
            assert n // 3 <= row["frame_index"] < n - n // 3 and row["clip_num_frames"] == n
            assert row["log_time_ns"] == t[row["media_frame"]]
            assert row["timestamp_s"] == pytest.approx((t[row["media_frame"]] - t[0]) / 1e9, abs=1e-6)
            assert row["caption"] == f"Robot hand sort {name}" and row["embodiment"] == "Robot hand"
            assert row["stream"].startswith("/camera/") and row["media_truncated"] is False
            assert row["episode_index"] is None
    assert summary["per_source"]["mcap"]["rows"] == 24


def test_the_only_image_topic_is_found_and_two_are_ambiguous(tmp_path):
    write_foxglove_protobuf(tmp_path / "one.mcap", 12)
    write_ros2(tmp_path / "two.mcap", 12)  # a second camera topic: the recipe must name one
    _, rows, errors = _build(tmp_path, [{"kind": "mcap", "media": ".", "text": "wipe the table"}])
    assert {r["media_path"] for r in rows} == {"one.mcap"} and all(_decoded(r) == r["media_frame"] for r in rows)
    assert [(e["clip_id"], e["reason"]) for e in errors] == [("two.mcap", "ambiguous_topic")]
    assert "/camera/side/compressed" in errors[0]["detail"]


def test_language_topic_segments_merge_repeated_instructions(tmp_path):
    language = [(T0 - 1000, "pick up the cup"), (T0 + 2 * 10**9, "pick up the cup"),  # re-published: one segment
                (T0 + 4 * 10**9, "place the cup in the sink"), (T0 + 6 * 10**9, "")]
    times = write_ros2(tmp_path / "episode.mcap", 80, language=language)
    _, rows, errors = _build(tmp_path, [{"kind": "mcap", "media": "episode.mcap", "image_topic": TOPIC,
                                         "clips": "language_topic", "language_topic": "/instruction"}])
    assert [(e["clip_id"], e["status"], e["reason"]) for e in errors] == [("episode.mcap#s0002", "skipped", "no_language")]
    segments = {"episode.mcap#s0000": ("pick up the cup", T0 - 1000, T0 + 4 * 10**9),
                "episode.mcap#s0001": ("place the cup in the sink", T0 + 4 * 10**9, T0 + 6 * 10**9)}
    assert {r["clip_id"] for r in rows} == set(segments)
    for row in rows:
        text, start, stop = segments[row["clip_id"]]
        in_segment = [k for k, t in enumerate(times) if start <= t < stop]
        assert row["text"] == text and row["caption"] == f"Robot hand {text}"
        assert _decoded(row) == row["media_frame"] and row["media_frame"] in in_segment
        assert row["frame_index"] == row["media_frame"] - in_segment[0]
        assert row["clip_num_frames"] == len(in_segment)
        assert row["timestamp_s"] == pytest.approx((times[row["media_frame"]] - times[in_segment[0]]) / 1e9, abs=1e-6)


def test_windows_with_a_metadata_caption_and_sidecar_segments(tmp_path):
    times = write_ros2(tmp_path / "run.mcap", 65, metadata={"task": {"instruction": "fold the towel"}})
    span = times[-1] + 3_000_000 - times[0]  # the distractor topic's last message ends the recording
    _, rows, errors = _build(tmp_path, [{"kind": "mcap", "media": "run.mcap", "image_topic": TOPIC, "clips": "windows",
                                         "window_s": 2.0, "text_metadata": "task/instruction"}], name="windows")
    assert errors == []
    expected = int(span // 2e9) + (1 if (span % 2e9) * 2 >= 2e9 else 0)
    assert len({r["clip_id"] for r in rows}) == expected == 3  # 6.4 s: three windows, the 0.4 s tail dropped
    for row in rows:
        w = int(row["clip_id"].rsplit("#w", 1)[1])
        assert times[0] + w * 2 * 10**9 <= row["log_time_ns"] < times[0] + (w + 1) * 2 * 10**9
        assert _decoded(row) == row["media_frame"] and row["text"] == "fold the towel"

    (tmp_path / "run.segments.json").write_text(json.dumps([
        {"start_ns": times[5], "stop_ns": times[20], "text": "reach for the towel"},
        {"start_ns": times[30], "stop_ns": times[50], "text": "fold it in half"},
        {"start_ns": "soon", "stop_ns": times[60], "text": "bad"},
    ]))
    _, rows, errors = _build(tmp_path, [{"kind": "mcap", "media": "run.mcap", "image_topic": TOPIC,
                                         "clips": "sidecar"}], name="sidecar")
    assert [(e["clip_id"], e["reason"]) for e in errors] == [("run.mcap#s0002", "malformed_row")]
    for row in rows:
        lo, hi = (5, 20) if row["clip_id"].endswith("#s0000") else (30, 50)  # stop_ns is inclusive
        assert row["clip_num_frames"] == hi - lo + 1
        assert lo <= row["media_frame"] <= hi and _decoded(row) == row["media_frame"]
        assert row["frame_index"] == row["media_frame"] - lo


def test_truncated_recording_fails_unless_the_recipe_allows_its_readable_part(tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    times = write_ros2(logs / "cut.mcap", 60)
    data = (logs / "cut.mcap").read_bytes()
    (logs / "cut.mcap").write_bytes(data[: int(len(data) * 0.6)])  # the recorder was killed
    source = {"kind": "mcap", "media": "logs", "image_topic": TOPIC, "text": "stack the blocks"}
    _, rows, errors = _build(tmp_path, [source], name="strict")
    assert rows == [] and [(e["status"], e["reason"]) for e in errors] == [("failed", "truncated_mcap")]
    assert "allow_truncated" in errors[0]["detail"]

    _, rows, errors = _build(tmp_path, [{**source, "allow_truncated": True}], name="lenient")
    assert errors == [] and len(rows) == 4
    n = rows[0]["clip_num_frames"]
    assert 10 < n < 60  # only the messages before the cut
    for row in rows:
        assert row["media_truncated"] is True and _decoded(row) == row["media_frame"]
        assert row["log_time_ns"] == times[row["media_frame"]] and n // 3 <= row["frame_index"] < n - n // 3

    # no summary to name the image topics: two image topics are still ambiguous, one is found
    no_topic = {k: v for k, v in source.items() if k != "image_topic"}
    _, rows, errors = _build(tmp_path, [{**no_topic, "allow_truncated": True}], name="no_topic")
    assert rows == [] and [e["reason"] for e in errors] == ["ambiguous_topic"]
    assert "/camera/side/compressed" in errors[0]["detail"] and TOPIC in errors[0]["detail"]
    proto_times = write_foxglove_protobuf(tmp_path / "proto.mcap", 40)
    data = (tmp_path / "proto.mcap").read_bytes()
    (tmp_path / "proto.mcap").write_bytes(data[: len(data) // 2])
    _, rows, errors = _build(tmp_path, [{**no_topic, "media": "proto.mcap", "allow_truncated": True}], name="proto")
    assert errors == [] and rows and all(r["stream"] == TOPIC and r["media_truncated"] for r in rows)
    assert all(_decoded(r) == r["media_frame"] and r["log_time_ns"] == proto_times[r["media_frame"]] for r in rows)


def test_unknown_encodings_and_broken_files_are_reported_by_reason(tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    write_foxglove_json(logs / "video.mcap", 10, schema_name="foxglove.CompressedVideo")
    write_ros2(logs / "depth.mcap", 10, kind="raw", encoding="16UC1", topic=TOPIC)
    (logs / "garbage.mcap").write_bytes(b"\x00" * 64)
    write_ros2(logs / "empty_topic.mcap", 10)
    write_ros2(logs / "damaged.mcap", 30)
    data = bytearray((logs / "damaged.mcap").read_bytes())
    data[len(data) // 3 : len(data) // 3 + 64] = bytes(64)  # a zeroed run inside a chunk; the footer is intact
    (logs / "damaged.mcap").write_bytes(bytes(data))
    sources = [{"kind": "mcap", "media": f"logs/{n}.mcap", "image_topic": TOPIC, "text": "x"}
               for n in ("video", "depth", "garbage", "damaged")]
    sources.append({"kind": "mcap", "media": "logs/empty_topic.mcap", "image_topic": "/camera/wrist", "text": "x"})
    _, rows, errors = _build(tmp_path, sources)
    assert rows == []
    reasons = {e["clip_id"]: (e["reason"], e["detail"]) for e in errors}
    assert reasons["video.mcap"][0] == "unsupported_encoding" and "foxglove.CompressedVideo" in reasons["video.mcap"][1]
    assert reasons["depth.mcap"][0] == "unsupported_encoding" and "16uc1" in reasons["depth.mcap"][1]
    assert reasons["garbage.mcap"][0] == "unreadable_mcap"
    assert reasons["damaged.mcap"][0] == "corrupt_mcap"
    assert reasons["empty_topic.mcap"][0] == "no_frames" and TOPIC in reasons["empty_topic.mcap"][1]


def test_recipe_rules_between_mcap_fields(tmp_path):
    (tmp_path / "a.mcap").write_bytes(b"")
    bad = {"name": "bad", "sources": [
        {"kind": "mcap", "media": "a.mcap", "clips": "language_topic"},
        {"kind": "mcap", "media": "a.mcap", "clips": "windows", "window_s": 0, "text": "a", "text_metadata": "b"},
        {"kind": "mcap", "media": "a.mcap", "sidecar": "{name}.json", "text": "x", "clipz": 1},
    ]}
    with pytest.raises(RecipeError) as e:
        load_recipe(write_recipe(tmp_path / "r.yaml", bad))
    msg = str(e.value)
    for expected in ("sources[0].language_topic: required", "sources[1]: clips: windows takes its caption",
                     "sources[1].text_metadata: expected name/key", "sources[1].window_s: must be > 0",
                     "sources[2].sidecar: bad name template", "sources[2].clipz: unknown key"):
        assert expected in msg
    ok = load_recipe(write_recipe(tmp_path / "ok.yaml", {"name": "ok", "sources": [
        {"kind": "mcap", "media": "a.mcap", "text": "open the drawer"}]}))
    assert ok.sources[0].embodiment == "Robot hand" and ok.sources[0].clips == "file"


def test_recordings_and_sidecars_linked_out_of_the_folder_are_refused(tmp_path):
    logs, outside = tmp_path / "logs", tmp_path / "outside"
    logs.mkdir()
    outside.mkdir()
    times = write_ros2(outside / "away.mcap", 30)
    (logs / "away.mcap").symlink_to(outside / "away.mcap")  # listed in the folder, lives elsewhere
    (logs / "store").mkdir()
    write_ros2(logs / "store" / "kept.mcap", 30)
    (logs / "kept.mcap").symlink_to("store/kept.mcap")  # a link that stays in the folder: read
    (logs / "more").symlink_to("store")  # a linked folder inside: walked like a folder
    (logs / "mounted").symlink_to(outside)  # a linked folder outside: refused, not walked
    source = {"kind": "mcap", "media": "logs", "image_topic": TOPIC, "text": "wipe"}
    _, rows, errors = _build(tmp_path, [source], name="linked")
    assert [(e["clip_id"], e["reason"]) for e in errors] == [("away.mcap", "path_escape"), ("mounted", "path_escape")]
    assert all("outside the source root" in e["detail"] for e in errors)
    assert {r["clip_id"] for r in rows} == {"kept.mcap", "more/kept.mcap", "store/kept.mcap"}
    assert all(_decoded(r) == r["media_frame"] for r in rows)

    (outside / "segments.json").write_text(json.dumps([{"start_ns": times[0], "stop_ns": times[9], "text": "x"}]))
    (logs / "store" / "kept.segments.json").symlink_to(outside / "segments.json")
    _, _, errors = _build(tmp_path, [{**source, "media": "logs/store", "clips": "sidecar"}], name="sidecar")
    assert [(e["clip_id"], e["reason"]) for e in errors] == [("kept.mcap", "path_escape")]


def test_one_corrupt_frame_keeps_the_good_frames_of_its_clip(tmp_path):
    """A real recording's shape: 3 PNG frames, the first with a bad IDAT CRC: 2 rows, not 0."""
    (tmp_path / "logs").mkdir()
    write_ros2(tmp_path / "logs" / "three.mcap", 3, image_format="png", damaged=frozenset({0}))
    assert cv2.imdecode(np.frombuffer(png_bytes(make_frame(0, W, H), bad_crc=True), np.uint8), cv2.IMREAD_COLOR) is None
    _, rows, errors = _build(tmp_path, [{"kind": "mcap", "media": "logs/three.mcap", "image_topic": TOPIC,
                                               "text": "stack the cups"}], frames_per_clip=4)
    assert errors == []
    assert sorted(row["media_frame"] for row in rows) == [1, 2]
    assert all(_decoded(row) == row["media_frame"] for row in rows)


def test_a_corrupt_frame_is_replaced_by_a_neighbour_inside_the_window(tmp_path):
    (tmp_path / "logs").mkdir()
    write_ros2(tmp_path / "logs" / "long.mcap", 40, image_format="png", damaged=frozenset(range(14, 26, 2)))
    _, rows, errors = _build(tmp_path, [{"kind": "mcap", "media": "logs/long.mcap", "image_topic": TOPIC,
                                         "text": "stack the cups"}], frames_per_clip=4)
    damaged = set(range(14, 26, 2))
    assert errors == [] and len(rows) >= 3
    assert all(_decoded(row) == row["media_frame"] and row["media_frame"] not in damaged for row in rows)
    assert all(13 <= row["media_frame"] <= 26 for row in rows)  # inside the middle third of 40
