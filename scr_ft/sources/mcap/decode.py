"""Frames of one image topic in two passes: log times first (the index), then only the chosen messages."""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np

from ...errors import ClipError
from .pixels import message_image
from .recording import Recording
from .schemas import IMAGE_SCHEMAS, SUPPORTED, Decoders, describe, schema_key


@dataclass
class TopicIndex:
    """Log times of one topic's messages in one file, sorted (ties keep file order)."""

    path: str
    topic: str
    kind: str
    times: list[int]
    truncated: str


def topic_index(path: str, topic: str | None, allow_truncated: bool) -> TopicIndex:
    """Pass 1 over a file: the log times of `topic` (None: the file's one image topic)."""
    with Recording(path, allow_truncated) as rec:
        found = rec.image_topics()
        if topic is None and rec.summary is not None:
            if len(found) != 1:
                raise ClipError("ambiguous_topic" if found else "no_image_topic",  # both: fix the recipe
                                f"{path}: set image_topic; image topics: {sorted(found) or 'none'}")
            topic = next(iter(found))
        per_topic: dict[str, tuple[dict, list]] = {}
        for seq, (schema, channel, msg) in enumerate(rec.records({topic} if topic else None)):
            key = schema_key(schema, channel)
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
        raise ClipError("unsupported_encoding", f"{path}: topic {topic} carries {', '.join(map(describe, keys))}; "
                                                f"scr-ft reads {SUPPORTED}")
    stamped.sort()
    return TopicIndex(path, topic, IMAGE_SCHEMAS[next(iter(keys))], [t for t, _ in stamped], rec.truncated)


def decode_ranks(index: TopicIndex, ranks: list[int], allow_truncated: bool,
                 bad: dict[int, ClipError] | None = None) -> dict[int, np.ndarray]:
    """Pass 2: decode the messages at the given ranks, identified by (log time, n-th at that time).

    `bad`: where given, a message whose payload or image is corrupt is recorded there (rank ->
    its error) instead of failing the clip, so the caller can keep the clip's good frames."""
    times = index.times
    wanted = {(times[r], r - bisect.bisect_left(times, times[r])): r for r in ranks}
    seen: dict[int, int] = {}
    out: dict[int, np.ndarray] = {}
    decoders = Decoders()
    with Recording(index.path, allow_truncated) as rec:
        for schema, channel, msg in rec.records({index.topic}, min(wanted)[0], max(wanted)[0] + 1):
            n = seen.get(msg.log_time, 0)
            seen[msg.log_time] = n + 1
            rank = wanted.get((msg.log_time, n))
            if rank is None:
                continue
            where = f"{index.path}:{index.topic}@{msg.log_time}"
            try:
                try:
                    decoded = decoders.decode(schema, channel, msg.data)
                except ClipError:
                    raise
                except Exception as e:  # a malformed CDR/protobuf/JSON payload
                    raise ClipError("corrupt_message", f"{where}: {type(e).__name__}: {e}") from e
                out[rank] = message_image(index.kind, decoded, where)
            except ClipError as e:
                if bad is None or e.reason not in ("corrupt_message", "corrupt_image"):
                    raise
                bad[rank] = e  # one damaged message: its neighbours are still good frames
            if len(out) + len(bad or ()) == len(wanted):
                break
    missing = sorted(set(ranks) - set(out) - set(bad or ()))
    if missing:
        raise ClipError("corrupt_mcap", f"{index.path}: messages {missing} of {index.topic} could not be read again")
    return out
