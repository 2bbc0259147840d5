"""How a recording is cut into clips (`clips:` in the recipe): file, windows, language_topic, sidecar."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator

from ... import fs
from ...config.recipe import McapConfig
from ...errors import ClipError, ClipSkipped
from ...types import Clip
from ..base import clip_path
from .pixels import msg_field
from .recording import Recording
from .schemas import Decoders

KIND = McapConfig.kind_name  # the Clip.source of every clip


def make_clip(rel: str, suffix: str, text: str, start: int | None, stop: int | None) -> Clip:
    clip = Clip(KIND, rel + suffix, rel, text.strip(), {"start_ns": start, "stop_ns": stop})
    if not clip.text:
        clip.reject = ("skipped", "no_language", f"{rel}{suffix}: no caption text")
    return clip


def clips_of(cfg, path: str, rel: str, root: str) -> Iterator[Clip]:
    """The clips of one recording (`path`, `rel` under the source's `root`), as the source config
    `cfg` cuts it."""
    if cfg.clips == "sidecar":
        yield from sidecar_clips(cfg, path, rel, root)
        return
    if cfg.clips == "file" and cfg.text_metadata is None:
        yield make_clip(rel, "", cfg.text or "", None, None)  # nothing to read before sampling
        return
    with Recording(path, cfg.allow_truncated) as rec:
        if cfg.clips == "language_topic":
            yield from language_clips(cfg, rec, rel)
            return
        text = cfg.text or ""
        if cfg.text_metadata is not None:
            text = metadata_text(cfg, rec, rel)
        if cfg.clips == "file":
            yield make_clip(rel, "", text, None, None)
            return
        yield from window_clips(cfg, rec, rel, text)


def window_clips(cfg, rec: Recording, rel: str, text: str) -> Iterator[Clip]:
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
            yield make_clip(rel, f"#w{i:04d}", text, start, stop)
        i, start = i + 1, stop
    if not kept:
        raise ClipSkipped("too_short", f"{rel}: the recording spans {(last - first) / 1e9:.3g} s, less than "
                                       f"half a window (window_s {cfg.window_s:g})")


def metadata_text(cfg, rec: Recording, rel: str) -> str:
    name, _, key = cfg.text_metadata.partition("/")
    for _, _, m in rec.records(None, metadata_only=True):
        if m.name == name and key in m.metadata:
            return m.metadata[key]
    raise ClipSkipped("no_language", f"{rel}: no metadata record {name!r} with key {key!r}")


def language_clips(cfg, rec: Recording, rel: str) -> Iterator[Clip]:
    topic = cfg.language_topic
    decoders = Decoders()
    changes: list[tuple[int, str]] = []
    for schema, channel, msg in rec.records({topic}):
        try:
            value = msg_field(decoders.decode(schema, channel, msg.data), "data")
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
        yield make_clip(rel, f"#s{i:04d}", text, start, stop)


def sidecar_clips(cfg, path: str, rel: str, root: str) -> Iterator[Clip]:
    stem = os.path.splitext(os.path.basename(rel))[0]
    side_rel = os.path.join(os.path.dirname(rel), cfg.sidecar.format(stem=stem))
    side = clip_path(root, side_rel, rel)  # the sidecar may be a symlink
    try:
        entries = json.loads(fs.read_bytes(side).decode("utf-8"))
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
            yield Clip(KIND, rel + suffix, rel, "", {"start_ns": None, "stop_ns": None},
                       reject=("failed", "malformed_row",
                               f"{os.path.basename(side)}[{i}]: needs integer start_ns <= stop_ns, got {entry!r}"))
            continue
        # stop_ns is the last included log time: the clip is [start_ns, stop_ns + 1)
        yield make_clip(rel, suffix, str(entry.get("text") or ""), entry["start_ns"], entry["stop_ns"] + 1)
