"""`McapSource` (kind `mcap`): lists a folder's recordings as clips and reads their frames."""

from __future__ import annotations

import bisect
import logging
import os
from collections.abc import Iterator

import numpy as np

from ... import fs
from ...config.recipe import McapConfig
from ...errors import ClipError, ClipSkipped
from ...types import Clip, Frame
from ..base import ChoosePositions, Source, clip_path, walk_inside
from .clips import clips_of
from .decode import TopicIndex, decode_ranks, topic_index
from .schemas import require_mcap

log = logging.getLogger(__name__)


class McapSource(Source, config=McapConfig, dataset="MCAP recordings"):

    def __init__(self, cfg):
        super().__init__(cfg)
        require_mcap()
        self._index: TopicIndex | None = None  # pass 1 of the last file, for its next clip

    # ---- listing ------------------------------------------------------------------------------

    def _files(self) -> list[tuple[str, bool]]:
        """(path, inside) of every recording, in order; `inside` False for a linked folder that
        leads out of the root (not entered)."""
        root = self.cfg.media
        if fs.is_file(root):
            return [(root, True)]
        found = []
        for dirpath, dirnames, filenames in walk_inside(root):
            if dirnames is None:
                found.append((dirpath, False))
                continue
            found.extend((fs.join(dirpath, f), True) for f in filenames if f.endswith(".mcap"))
        return found

    def _rel(self, path: str) -> str:
        root = self.cfg.media
        return os.path.basename(path) if fs.is_file(root) else os.path.relpath(path, root)

    def _root(self) -> str:
        root = self.cfg.media
        return os.path.dirname(root) if fs.is_file(root) else root

    def _path(self, rel: str, where: str) -> str:
        if fs.is_file(self.cfg.media):  # the recipe names the recording itself
            return self.cfg.media
        return clip_path(self.cfg.media, rel, where)  # a listed recording may be a symlink

    def list_clips(self) -> Iterator[Clip]:
        for path, ok in self._files():
            rel = self._rel(path)
            try:
                if not ok:
                    raise ClipError("path_escape", f"{rel}: a link to {os.path.realpath(path)}, outside the source "
                                                   f"root {os.path.realpath(self.cfg.media)}; not read")
                yield from clips_of(self.cfg, self._path(rel, rel), rel, self._root())
            except ClipError as e:  # the recording cannot even be cut into clips: one entry that says why
                status = "skipped" if isinstance(e, ClipSkipped) else "failed"
                yield Clip(self.kind, rel, rel, "", {"start_ns": None, "stop_ns": None},
                           reject=(status, e.reason, e.detail))

    # ---- reading ------------------------------------------------------------------------------

    def _topic_index(self, path: str) -> TopicIndex:
        if self._index is None or self._index.path != path:
            self._index = None
            self._index = topic_index(path, self.cfg.image_topic, self.cfg.allow_truncated)
        return self._index

    def _decode_good(self, index: TopicIndex, lo: int, positions: list[int]) -> dict[int, np.ndarray]:
        """Images of the chosen frames (by rank); a corrupt one is replaced by its nearest unchosen
        neighbour inside the chosen span (the sampler's window), else left out. Raises the first
        frame's error when no frame decodes."""
        bad: dict[int, ClipError] = {}
        images = decode_ranks(index, [lo + p for p in positions], self.cfg.allow_truncated, bad)
        if bad:
            span = range(min(positions), max(positions) + 1)
            taken = set(positions)
            spare = []
            for rank in sorted(bad):
                near = sorted((p for p in span if p not in taken), key=lambda p: (abs(p - (rank - lo)), p))
                if near:
                    taken.add(near[0])
                    spare.append(lo + near[0])
            more_bad: dict[int, ClipError] = {}
            if spare:
                images.update(decode_ranks(index, spare, self.cfg.allow_truncated, more_bad))
            log.warning("%s: %d corrupt frame(s) of %s left out (%s)%s", index.path, len(bad), index.topic,
                        next(iter(bad.values())).detail, f", {len(spare) - len(more_bad)} replaced by a neighbour"
                        if spare else "")
            if not images:
                raise next(iter(bad.values()))
        return images

    def read_frames(self, clip: Clip, choose: ChoosePositions) -> list[Frame]:
        path = self._path(clip.media_path, clip.clip_id)
        if not fs.is_file(path):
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
        images = self._decode_good(index, lo, positions)
        positions = sorted(r - lo for r in images)
        clip.meta["provenance"] = {"stream": index.topic, "media_truncated": bool(index.truncated)}
        clip.meta["frame_provenance"] = {p: {"log_time_ns": times[lo + p]} for p in positions}
        return [
            Frame(position=p, frame_index=p, timestamp_s=(times[lo + p] - times[lo]) / 1e9, media_frame=lo + p,
                  image_bgr=images[lo + p])
            for p in positions
        ]
