"""MCAP robot recordings: the image messages of one topic, cut into clips, located by log time.

Image channels read (schema encoding / message encoding / schema name):
  - ros2msg / cdr / sensor_msgs/msg/CompressedImage   (format jpeg | png | webp ...)
  - ros2msg / cdr / sensor_msgs/msg/Image             (rgb8, bgr8, rgba8, bgra8, mono8, mono16)
  - protobuf / protobuf, jsonschema / json: foxglove.CompressedImage and foxglove.RawImage
Anything else on the image topic (foxglove.CompressedVideo, depth images, ROS 1 bags...) fails
the clip as `unsupported_encoding`, naming what was found: nothing is guessed.

A recording is cut into clips by `clips`:
  - `file`: the whole recording is one clip;
  - `windows`: consecutive `window_s` windows from the recording's first message;
  - `language_topic`: a segment starts at each instruction message (std_msgs/msg/String, or JSON
    `{"data": ...}`) and runs to the next different one (re-published identical instructions are
    merged) or to the end of the recording;
  - `sidecar`: a JSON file beside the recording, `[{"start_ns", "stop_ns", "text"}]` in log time.

A clip's frames are the topic's messages whose log time lies in the clip, in log-time order
(ties in file order); `frame_index` is the 0-based position in the clip, `media_frame` the rank
of the message on its topic in the whole file, `timestamp_s` the seconds since the clip's first
frame, and the row's `log_time_ns` the message's own log time.

Truncated files (a recorder killed mid-write: no footer or summary) fail as `truncated_mcap`
unless `allow_truncated: true`, in which case the messages before the damage are read by a
streaming pass and the rows say `media_truncated = true`.
"""

from __future__ import annotations

import base64
import bisect
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ClipError, ClipSkipped
from ..media import decode_image
from ..types import Clip, Frame
from .base import ChoosePositions, Source

# (schema encoding, message encoding, schema name) -> "compressed" | "raw"
IMAGE_SCHEMAS = {
    ("ros2msg", "cdr", "sensor_msgs/msg/CompressedImage"): "compressed",
    ("ros2msg", "cdr", "sensor_msgs/msg/Image"): "raw",
    ("protobuf", "protobuf", "foxglove.CompressedImage"): "compressed",
    ("protobuf", "protobuf", "foxglove.RawImage"): "raw",
    ("jsonschema", "json", "foxglove.CompressedImage"): "compressed",
    ("jsonschema", "json", "foxglove.RawImage"): "raw",
}
SUPPORTED = "sensor_msgs/msg/CompressedImage, sensor_msgs/msg/Image (CDR); foxglove.CompressedImage, foxglove.RawImage (protobuf or JSON)"
_COMPRESSED_FORMATS = ("jpeg", "jpg", "png", "webp")
_MAGIC = ((b"\xff\xd8", "jpeg"), (b"\x89PNG", "png"), (b"RIFF", "webp"))


# The standard ROS 2 definitions (concatenated with their dependencies, as rosbag2 writes them),
# for recorders that leave a schema record's text empty.
_ROS2_TIME = "builtin_interfaces/Time stamp\nstring frame_id\n" + "=" * 80 + \
    "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_ROS2_HEADER = "=" * 80 + "\nMSG: std_msgs/Header\n" + _ROS2_TIME
ROS2_BUILTIN_DEFINITIONS = {
    "sensor_msgs/msg/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data\n" + _ROS2_HEADER,
    "sensor_msgs/msg/Image": "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
                             "uint8 is_bigendian\nuint32 step\nuint8[] data\n" + _ROS2_HEADER,
    "std_msgs/msg/String": "string data\n",
}


def _with_builtin_definition(schema, channel):
    """The schema, or for a ROS 2 schema with an empty definition, one holding the built-in text."""
    if schema is None or schema.encoding != "ros2msg" or schema.data.strip():
        return schema
    name = _schema_key(schema, channel)[2]
    if name not in ROS2_BUILTIN_DEFINITIONS:
        raise ClipError("unsupported_encoding", f"schema {schema.name!r} has an empty definition and is not one of "
                                                f"the built-in ROS 2 types ({', '.join(ROS2_BUILTIN_DEFINITIONS)})")
    from mcap.records import Schema

    return Schema(id=schema.id, name=name, encoding=schema.encoding, data=ROS2_BUILTIN_DEFINITIONS[name].encode())


def _require_mcap() -> None:
    try:
        import mcap.reader  # noqa: F401
        import mcap_protobuf.decoder  # noqa: F401
        import mcap_ros2.decoder  # noqa: F401
    except ImportError as e:
        raise ImportError(
            f"the mcap source needs the MCAP readers ({e.name} is missing): pip install 'scr-ft[mcap]'"
        ) from e


def _schema_key(schema, channel) -> tuple[str, str, str]:
    if schema is None:
        return ("", channel.message_encoding, "")
    name = schema.name
    if schema.encoding == "ros2msg" and "/msg/" not in name and name.count("/") == 1:
        name = name.replace("/", "/msg/")  # sensor_msgs/Image is the same type
    encoding = schema.encoding or ("jsonschema" if channel.message_encoding == "json" else "")
    return (encoding, channel.message_encoding, name)


def _describe(key: tuple[str, str, str]) -> str:
    return f"{key[2] or '<no schema>'} ({key[0] or '-'}/{key[1]})"


class _Decoders:
    """Message decoders for one file (schema ids are per file)."""

    def __init__(self):
        from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
        from mcap_ros2.decoder import DecoderFactory as Ros2Decoders

        self._factories = (Ros2Decoders(), ProtobufDecoders())
        self._cache: dict[int, Any] = {}

    def decode(self, schema, channel, data: bytes) -> Any:
        if channel.message_encoding == "json":
            return json.loads(data)
        fn = self._cache.get(channel.id)
        if fn is None:
            schema = _with_builtin_definition(schema, channel)
            for factory in self._factories:
                try:
                    fn = factory.decoder_for(channel.message_encoding, schema)
                except Exception as e:  # a definition the decoder cannot parse: say so, not a traceback
                    raise ClipError("unsupported_encoding", f"schema {_describe(_schema_key(schema, channel))}: "
                                                            f"its definition does not parse ({type(e).__name__}: {e})") from e
                if fn is not None:
                    break
            if fn is None:
                raise ClipError("unsupported_encoding", f"no decoder for {_describe(_schema_key(schema, channel))}")
            self._cache[channel.id] = fn
        return fn(data)


def _field(msg: Any, name: str, default: Any = None) -> Any:
    return msg.get(name, default) if isinstance(msg, dict) else getattr(msg, name, default)


def _payload(msg: Any) -> bytes:
    data = _field(msg, "data", b"")
    if isinstance(data, str):  # JSON encodes bytes as base64
        return base64.b64decode(data)
    return bytes(data)


def message_image(kind: str, msg: Any, where: str) -> np.ndarray:
    """BGR uint8 image of a decoded CompressedImage / Image / RawImage message."""
    data = _payload(msg)
    if kind == "compressed":
        fmt = str(_field(msg, "format", "") or "").lower()
        if not fmt:  # some recorders leave it empty: the bytes say what they are
            fmt = next((name for magic, name in _MAGIC if data.startswith(magic)), "")
        if "compresseddepth" in fmt or not any(f in fmt for f in _COMPRESSED_FORMATS):
            raise ClipError("unsupported_encoding", f"{where}: compressed image format {fmt or '<empty>'!r} "
                                                    f"(supported: {', '.join(_COMPRESSED_FORMATS)})")
        return decode_image(data, where)
    height, width = int(_field(msg, "height", 0)), int(_field(msg, "width", 0))
    encoding = str(_field(msg, "encoding", "")).lower()
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "mono16": 2}.get(encoding)
    if channels is None:
        raise ClipError("unsupported_encoding", f"{where}: raw image encoding {encoding!r} "
                                                "(supported: rgb8, bgr8, rgba8, bgra8, mono8, mono16)")
    row = width * channels
    step = int(_field(msg, "step", 0) or row)
    if height <= 0 or width <= 0 or step < row or len(data) < step * (height - 1) + row:
        raise ClipError("corrupt_image", f"{where}: {len(data)} bytes for {width}x{height} {encoding}, step {step}")
    rows = np.frombuffer(data, np.uint8, count=step * (height - 1) + row)
    rows = np.lib.stride_tricks.as_strided(rows, (height, row), (step, 1))
    if encoding == "mono16":
        big = bool(_field(msg, "is_bigendian", False))
        pixels = rows.copy().view(">u2" if big else "<u2").reshape(height, width)
        gray = (pixels >> 8).astype(np.uint8)
        return np.repeat(gray[..., None], 3, axis=2)
    img = rows.reshape(height, width, channels) if channels > 1 else rows.reshape(height, width, 1)
    if encoding == "rgb8":
        return np.ascontiguousarray(img[..., ::-1])
    if encoding in ("bgra8", "rgba8"):
        img = img[..., :3]
        return np.ascontiguousarray(img[..., ::-1] if encoding == "rgba8" else img)
    if encoding == "mono8":
        return np.repeat(img, 3, axis=2)
    return np.ascontiguousarray(img)


class _Recording:
    """One open .mcap file: the indexed (seeking) reader, or a streaming pass if it is truncated."""

    def __init__(self, path: str, allow_truncated: bool):
        from mcap.exceptions import McapError
        from mcap.reader import SeekingReader

        self.path = path
        self.truncated = ""  # why the streaming fallback was used ("" when the file is whole)
        self.summary = None
        try:
            self._file = open(path, "rb")  # noqa: SIM115 - closed by close() / __exit__
        except OSError as e:
            raise ClipError("missing_media", f"{path}: {e.strerror}") from e
        try:
            self.reader = SeekingReader(self._file, validate_crcs=True)  # a damaged chunk fails, not decodes
        except (McapError, EOFError, ValueError) as e:  # bad magic, empty file
            self.close()
            raise ClipError("unreadable_mcap", f"{path}: not an MCAP file ({type(e).__name__}: {e})") from e
        try:
            self.summary = self.reader.get_summary()
        except (McapError, EOFError, ValueError, OSError) as e:  # no footer: the recorder stopped mid-file
            if not allow_truncated:
                self.close()
                raise ClipError("truncated_mcap", f"{path}: no readable footer/summary ({type(e).__name__}: {e}); "
                                                  "set allow_truncated: true to use the readable part") from e
            self.truncated = f"{type(e).__name__}: {e}"

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> _Recording:  # noqa: PYI034
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def records(self, topics: set[str] | None, start: int | None = None, stop: int | None = None,
                metadata_only: bool = False) -> Iterator[tuple[Any, Any, Any]]:
        """(schema, channel, message) in file order, log time in [start, stop); or (None, None, Metadata)."""
        try:
            if self.truncated:
                yield from self._stream(topics, start, stop, metadata_only)
            elif metadata_only:
                yield from ((None, None, m) for m in self.reader.iter_metadata())
            else:
                yield from self.reader.iter_messages(topics=sorted(topics) if topics is not None else None,
                                                     log_time_order=False, starting_at=start, ending_before=stop)
        except Exception as e:  # McapError, EndOfFile, and zstd/lz4 errors of a damaged chunk (own types)
            if self.truncated:
                return  # the readable part ends here
            raise ClipError("corrupt_mcap", f"{self.path}: {type(e).__name__}: {e}") from e

    def _stream(self, topics, start, stop, metadata_only):
        from mcap.records import Channel, Message, Metadata, Schema
        from mcap.stream_reader import StreamReader

        self._file.seek(0)
        schemas, channels = {}, {}
        for rec in StreamReader(self._file, validate_crcs=True).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Metadata) and metadata_only:
                yield None, None, rec
            elif isinstance(rec, Message) and not metadata_only:
                channel = channels.get(rec.channel_id)
                if channel is None or (topics is not None and channel.topic not in topics):
                    continue
                if (start is not None and rec.log_time < start) or (stop is not None and rec.log_time >= stop):
                    continue
                yield schemas.get(channel.schema_id), channel, rec

    def image_topics(self) -> dict[str, tuple[str, str, str]]:
        """Topic -> schema key of the channels whose schema is an image type (from the summary)."""
        if self.summary is None:
            return {}
        out = {}
        for channel in self.summary.channels.values():
            key = _schema_key(self.summary.schemas.get(channel.schema_id), channel)
            if key in IMAGE_SCHEMAS:
                out[channel.topic] = key
        return out

    def span(self) -> tuple[int, int] | None:
        """[first, last] message log time of the recording, from its statistics when it has them."""
        stats = self.summary.statistics if self.summary is not None else None
        if stats is not None and stats.message_count:
            return stats.message_start_time, stats.message_end_time
        times = [m.log_time for _, _, m in self.records(None)]
        return (min(times), max(times)) if times else None


@dataclass
class _TopicIndex:
    """Log times of one topic's messages in one file, sorted (ties keep file order)."""

    path: str
    topic: str
    kind: str
    times: list[int]
    truncated: str


class McapSource(Source):
    kind = "mcap"

    def __init__(self, cfg):
        super().__init__(cfg)
        _require_mcap()
        self._index: _TopicIndex | None = None

    # ---- listing ------------------------------------------------------------------------------

    def _files(self) -> list[str]:
        root = self.cfg.media
        if os.path.isfile(root):
            return [root]
        found = []
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames.sort()
            found.extend(os.path.join(dirpath, f) for f in sorted(filenames) if f.endswith(".mcap"))
        return found

    def _rel(self, path: str) -> str:
        root = self.cfg.media
        return os.path.basename(path) if os.path.isfile(root) else os.path.relpath(path, root)

    def _root(self) -> str:
        root = self.cfg.media
        return os.path.dirname(root) if os.path.isfile(root) else root

    def list_clips(self) -> Iterator[Clip]:
        for path in self._files():
            rel = self._rel(path)
            try:
                yield from self._clips_of(path, rel)
            except ClipError as e:  # the recording cannot even be cut into clips: one entry that says why
                status = "skipped" if isinstance(e, ClipSkipped) else "failed"
                yield Clip(self.kind, rel, rel, "", {"start_ns": None, "stop_ns": None},
                           reject=(status, e.reason, e.detail))

    def _clip(self, rel: str, suffix: str, text: str, start: int | None, stop: int | None) -> Clip:
        clip = Clip(self.kind, rel + suffix, rel, text.strip(), {"start_ns": start, "stop_ns": stop})
        if not clip.text:
            clip.reject = ("skipped", "no_language", f"{rel}{suffix}: no caption text")
        return clip

    def _clips_of(self, path: str, rel: str) -> Iterator[Clip]:
        cfg = self.cfg
        if cfg.clips == "sidecar":
            yield from self._sidecar_clips(path, rel)
            return
        if cfg.clips == "file" and cfg.text_metadata is None:
            yield self._clip(rel, "", cfg.text or "", None, None)  # nothing to read before sampling
            return
        with _Recording(path, cfg.allow_truncated) as rec:
            if cfg.clips == "language_topic":
                yield from self._language_clips(rec, rel)
                return
            text = cfg.text or ""
            if cfg.text_metadata is not None:
                text = self._metadata_text(rec, rel)
            if cfg.clips == "file":
                yield self._clip(rel, "", text, None, None)
                return
            span = rec.span()
            if span is None:
                raise ClipError("no_frames", f"{rel}: the recording holds no messages")
            width = round(cfg.window_s * 1e9)
            first, last = span
            i, start, kept = 0, first, 0
            while start <= last:
                stop = start + width
                if stop - 1 <= last or (last - start + 1) * 2 >= width:  # drop a tail shorter than half a window
                    kept += 1
                    yield self._clip(rel, f"#w{i:04d}", text, start, stop)
                i, start = i + 1, stop
            if not kept:
                raise ClipSkipped("too_short", f"{rel}: the recording spans {(last - first) / 1e9:.3g} s, less than "
                                               f"half a window (window_s {cfg.window_s:g})")

    def _metadata_text(self, rec: _Recording, rel: str) -> str:
        name, _, key = self.cfg.text_metadata.partition("/")
        for _, _, m in rec.records(None, metadata_only=True):
            if m.name == name and key in m.metadata:
                return m.metadata[key]
        raise ClipSkipped("no_language", f"{rel}: no metadata record {name!r} with key {key!r}")

    def _language_clips(self, rec: _Recording, rel: str) -> Iterator[Clip]:
        topic = self.cfg.language_topic
        decoders = _Decoders()
        changes: list[tuple[int, str]] = []
        for schema, channel, msg in rec.records({topic}):
            try:
                value = _field(decoders.decode(schema, channel, msg.data), "data")
            except ClipError:
                raise
            except Exception as e:  # a malformed CDR/JSON payload
                raise ClipError("malformed_annotations", f"{rel}: {topic} message at {msg.log_time}: {e}") from e
            if not isinstance(value, str):
                raise ClipError("unsupported_encoding", f"{rel}: {topic} messages have no string `data` field "
                                                        "(expected std_msgs/msg/String or JSON {\"data\": ...})")
            changes.append((msg.log_time, value.strip()))
        changes.sort(key=lambda c: c[0])
        merged = [c for i, c in enumerate(changes) if i == 0 or c[1] != changes[i - 1][1]]
        if not merged:
            raise ClipSkipped("no_language", f"{rel}: no messages on {topic}")
        span = rec.span()
        end = (span[1] if span else merged[-1][0]) + 1
        for i, (start, text) in enumerate(merged):
            stop = merged[i + 1][0] if i + 1 < len(merged) else end
            yield self._clip(rel, f"#s{i:04d}", text, start, stop)

    def _sidecar_clips(self, path: str, rel: str) -> Iterator[Clip]:
        stem = os.path.splitext(os.path.basename(path))[0]
        side = os.path.join(os.path.dirname(path), self.cfg.sidecar.format(stem=stem))
        try:
            with open(side, encoding="utf-8") as f:
                entries = json.load(f)
        except FileNotFoundError as e:
            raise ClipError("missing_annotations", f"{rel}: no sidecar {os.path.basename(side)}") from e
        except (OSError, json.JSONDecodeError) as e:
            raise ClipError("malformed_annotations", f"{side}: {e}") from e
        if not isinstance(entries, list):
            raise ClipError("malformed_annotations", f"{side}: expected a JSON list of {{start_ns, stop_ns, text}}")
        for i, entry in enumerate(entries):
            suffix = f"#s{i:04d}"
            ok = isinstance(entry, dict) and all(isinstance(entry.get(k), int) and not isinstance(entry.get(k), bool)
                                                 for k in ("start_ns", "stop_ns"))
            if not ok or entry["stop_ns"] < entry["start_ns"]:
                yield Clip(self.kind, rel + suffix, rel, "", {"start_ns": None, "stop_ns": None},
                           reject=("failed", "malformed_row",
                                   f"{os.path.basename(side)}[{i}]: needs integer start_ns <= stop_ns, got {entry!r}"))
                continue
            # stop_ns is the last included log time: the clip is [start_ns, stop_ns + 1)
            yield self._clip(rel, suffix, str(entry.get("text") or ""), entry["start_ns"], entry["stop_ns"] + 1)

    # ---- reading ------------------------------------------------------------------------------

    def _topic_index(self, path: str) -> _TopicIndex:
        """Pass 1 over a file (cached for the next clip of the same file): the topic's log times."""
        if self._index is not None and self._index.path == path:
            return self._index
        self._index = None
        with _Recording(path, self.cfg.allow_truncated) as rec:
            topic = self.cfg.image_topic
            found = rec.image_topics()
            if topic is None and rec.summary is not None:
                if len(found) != 1:
                    raise ClipError("ambiguous_topic" if found else "no_image_topic",  # both: fix the recipe
                                    f"{path}: set image_topic; image topics: {sorted(found) or 'none'}")
                topic = next(iter(found))
            per_topic: dict[str, tuple[dict, list]] = {}
            for seq, (schema, channel, msg) in enumerate(rec.records({topic} if topic else None)):
                key = _schema_key(schema, channel)
                if topic is None and key not in IMAGE_SCHEMAS:
                    continue  # no summary to name the image topics: every image-typed channel is a candidate
                keys, stamped = per_topic.setdefault(channel.topic, ({}, []))
                keys[key] = True
                stamped.append((msg.log_time, seq))
        if topic is None and len(per_topic) > 1:
            raise ClipError("ambiguous_topic", f"{path}: set image_topic; image topics: {sorted(per_topic)}")
        if topic is None and per_topic:
            topic = next(iter(per_topic))
        keys, stamped = per_topic.get(topic, ({}, []))
        if not stamped:
            raise ClipError("no_frames", f"{path}: no messages on {topic or 'any image topic'} "
                                         f"(image topics in the summary: {sorted(found) or 'none'})")
        bad = [k for k in keys if k not in IMAGE_SCHEMAS]
        if bad or len(keys) > 1:
            raise ClipError("unsupported_encoding", f"{path}: topic {topic} carries {', '.join(map(_describe, keys))}; "
                                                    f"scr-ft reads {SUPPORTED}")
        stamped.sort()
        self._index = _TopicIndex(path, topic, IMAGE_SCHEMAS[next(iter(keys))], [t for t, _ in stamped], rec.truncated)
        return self._index

    def _decode(self, index: _TopicIndex, ranks: list[int]) -> dict[int, np.ndarray]:
        """Pass 2: decode the messages at the given ranks, identified by (log time, n-th at that time)."""
        times = index.times
        wanted = {(times[r], r - bisect.bisect_left(times, times[r])): r for r in ranks}
        seen: dict[int, int] = {}
        out: dict[int, np.ndarray] = {}
        decoders = _Decoders()
        with _Recording(index.path, self.cfg.allow_truncated) as rec:
            for schema, channel, msg in rec.records({index.topic}, min(wanted)[0], max(wanted)[0] + 1):
                n = seen.get(msg.log_time, 0)
                seen[msg.log_time] = n + 1
                rank = wanted.get((msg.log_time, n))
                if rank is None:
                    continue
                where = f"{index.path}:{index.topic}@{msg.log_time}"
                try:
                    decoded = decoders.decode(schema, channel, msg.data)
                except ClipError:
                    raise
                except Exception as e:  # a malformed CDR/protobuf/JSON payload
                    raise ClipError("corrupt_message", f"{where}: {type(e).__name__}: {e}") from e
                out[rank] = message_image(index.kind, decoded, where)
                if len(out) == len(wanted):
                    break
        missing = sorted(set(ranks) - set(out))
        if missing:
            raise ClipError("corrupt_mcap", f"{index.path}: messages {missing} of {index.topic} could not be read again")
        return out

    def read_frames(self, clip: Clip, choose: ChoosePositions) -> list[Frame]:
        path = os.path.join(self._root(), clip.media_path)
        if not os.path.isfile(path):
            raise ClipError("missing_media", f"{path}: no such file")
        index = self._topic_index(path)
        times = index.times
        start, stop = clip.meta.get("start_ns"), clip.meta.get("stop_ns")
        lo = 0 if start is None else bisect.bisect_left(times, start)
        hi = len(times) if stop is None else bisect.bisect_left(times, stop)
        if hi <= lo:
            raise ClipSkipped("no_frames", f"{clip.clip_id}: no {index.topic} messages in [{start}, {stop})")
        clip.meta["num_frames"] = hi - lo
        positions = choose(hi - lo)
        images = self._decode(index, [lo + p for p in positions])
        clip.meta["provenance"] = {"stream": index.topic, "media_truncated": bool(index.truncated)}
        clip.meta["frame_provenance"] = {p: {"log_time_ns": times[lo + p]} for p in positions}
        return [
            Frame(position=p, frame_index=p, timestamp_s=(times[lo + p] - times[lo]) / 1e9, media_frame=lo + p,
                  image_bgr=images[lo + p])
            for p in positions
        ]


__all__ = ["IMAGE_SCHEMAS", "McapSource", "message_image"]
