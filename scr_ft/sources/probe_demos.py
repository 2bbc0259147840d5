"""scr-ft's own probe demos (`scr-ft probe-demos`): <demos>/<task>/episode_*.parquet, one JPEG per camera per row.

A clip is one episode seen from one camera (`cameras`, default the demos' first); its caption text
is the task's instruction (`scr_ft.demo_format.INSTRUCTIONS`, e.g. "turn on the light switch"), so
with the default embodiment a caption reads "Robot hand turn on the light switch". Only the
chosen rows' JPEGs are decoded. The folder's demos.json names its tasks and cameras; this source
needs pyarrow only, not the simulator.
"""

from __future__ import annotations

from collections.abc import Iterator

import pyarrow.parquet as pq

from .. import fs
from ..config.recipe import ProbeDemosConfig
from ..demo_format import DEMO_FPS, EPISODE_PREFIX, EPISODE_SUFFIX, INSTRUCTIONS, SUMMARY_FILE, image_column
from ..errors import ClipError
from ..media.image import decode_image
from ..types import Clip, Frame
from .base import ChoosePositions, Source, SourceError, clip_path, read_json


class ProbeDemosSource(Source, config=ProbeDemosConfig, dataset="scr-ft probe demos"):

    def _summary(self) -> dict:
        return read_json(fs.join(self.cfg.media, SUMMARY_FILE),
                         f"write demos with `scr-ft probe-demos --out {self.cfg.media}`")

    def list_clips(self) -> Iterator[Clip]:
        doc = self._summary()
        have = list(doc.get("config", {}).get("cameras", []))
        cameras = list(self.cfg.cameras or have[:1])
        missing = [c for c in cameras if c not in have]
        if missing or not cameras:
            raise SourceError(f"{self.cfg.media}: demos have cameras {have}, the recipe asks for {missing or cameras}")
        tasks = self.cfg.tasks or sorted(doc.get("tasks", {}))
        for task in tasks:
            if task not in INSTRUCTIONS:
                raise SourceError(f"{self.cfg.media}: task {task!r} has no instruction (known: {', '.join(INSTRUCTIONS)})")
            folder = fs.join(self.cfg.media, task)
            names = sorted(n for n in fs.listdir(folder) if n.startswith(EPISODE_PREFIX) and n.endswith(EPISODE_SUFFIX)) \
                if fs.is_dir(folder) else []
            for name in names:
                for cam in cameras:
                    rel = f"{task}/{name}"
                    yield Clip(self.kind, f"{task}/{name[:-len(EPISODE_SUFFIX)]}/{cam}", rel, INSTRUCTIONS[task],
                               {"camera": cam, "task": task})

    def read_frames(self, clip: Clip, choose: ChoosePositions) -> list[Frame]:
        path = clip_path(self.cfg.media, clip.media_path, clip.clip_id)  # a task folder or episode may be a symlink
        column = image_column(clip.meta["camera"])
        try:
            table = pq.read_table(fs.open_input(path) if fs.is_remote(path) else path,
                                  columns=["frame_index", column])
        except FileNotFoundError as e:
            raise ClipError("missing_media", f"{path}: no such file") from e
        except (OSError, KeyError, ValueError) as e:  # pyarrow raises ArrowInvalid (a ValueError) on a bad file
            raise ClipError("decode_failed", f"{path}: {e}") from e
        n = table.num_rows
        if n == 0:
            raise ClipError("missing_media", f"{path}: no rows")
        clip.meta["num_frames"] = n
        index, images = table.column("frame_index"), table.column(column)
        frames = []
        for p in choose(n):
            fi = int(index[p].as_py())
            frames.append(Frame(position=p, frame_index=fi, timestamp_s=fi / DEMO_FPS, media_frame=p,
                                image_bgr=decode_image(images[p].as_py(), f"{path} row {p} {column}")))
        return frames
