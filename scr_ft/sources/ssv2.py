"""Something-Something-v2: labels/*.json and one WebM per clip; the clip is the whole video.

WebM carries no frame count, so every frame is decoded once (clips are 2-5 s at 12 fps) and only
the sampled ones are converted to BGR. A truncated
WebM still opens and reports its full duration but decodes only part: fewer frames than the
duration implies fails the clip as `truncated_video` instead of passing for a short clip.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

from ..config.recipe import SSv2Config
from ..errors import ClipError
from ..media import VideoReader, to_bgr
from ..types import Clip, Frame
from .base import ChoosePositions, Source, SourceError, clip_path, read_json

# Decoded frames may fall short of duration * fps by rounding; more than this is truncation.
_TRUNCATION_SLACK = 2


class SSv2Source(Source, config=SSv2Config, dataset="Something-Something-v2",
                 license="LicenseRef-Something-Something-v2"):

    def list_clips(self) -> Iterator[Clip]:
        files = self.cfg.annotations if isinstance(self.cfg.annotations, list) else [self.cfg.annotations]
        clips = []
        for path in files:
            entries = read_json(path, "the recipe's annotations must name an SS-v2 labels file")
            if not isinstance(entries, list):
                raise SourceError(f"{path}: expected a JSON list of {{id, label, template, placeholders}}")
            for i, entry in enumerate(entries):
                clips.append(self._clip(entry, f"{os.path.basename(path)}[{i}]"))
        clips.sort(key=lambda c: (len(c.clip_id), c.clip_id))  # numeric order for integer ids
        return iter(clips)

    def _clip(self, entry, where: str) -> Clip:
        if not isinstance(entry, dict) or "id" not in entry:
            return Clip(self.kind, f"<{where}>", "", "", {"row": where},
                        reject=("failed", "malformed_row", f"{where}: entry without an id"))
        clip_id = str(entry["id"])
        label = entry.get("label")
        text = label.strip() if isinstance(label, str) else ""
        clip = Clip(self.kind, clip_id, f"{clip_id}.webm", text, {"row": where})
        if label is not None and not isinstance(label, str):
            why = f"{where}: id {clip_id}: label is a JSON {type(label).__name__}, not a string"
            clip.reject = ("failed", "malformed_row", why)
        elif not text:
            # test.json lists ids only: there is no caption to train on
            clip.reject = ("skipped", "no_language", f"{where}: id {clip_id} has no label")
        return clip

    def inputs(self, clip: Clip, choose: ChoosePositions) -> list[tuple[str, dict | None, bool]]:
        try:
            return [(self._video_path(clip), None, True)]
        except ClipError:
            return []  # the read says so

    def _video_path(self, clip: Clip) -> str:
        return clip_path(self.cfg.media, clip.media_path, clip.meta.get("row", ""))  # the id names the file

    def read_frames(self, clip: Clip, choose: ChoosePositions) -> list[Frame]:
        path = self._video_path(clip)
        with VideoReader(path) as video:
            frames = video.decode_all()
            fps, expected = video.fps, video.reported_frames
        if not frames:
            raise ClipError("decode_failed", f"{path}: no decodable frames")
        if expected > 0 and len(frames) < expected - _TRUNCATION_SLACK:
            raise ClipError("truncated_video", f"{path}: decoded {len(frames)} of {expected} frames the duration implies")
        fps = fps if fps > 0 else 12.0
        clip.meta["num_frames"] = len(frames)
        return [
            Frame(position=p, frame_index=p, timestamp_s=p / fps, media_frame=p, image_bgr=to_bgr(frames[p]))
            for p in choose(len(frames))
        ]
