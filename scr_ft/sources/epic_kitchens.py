"""EPIC-KITCHENS-100: the 15-column narration CSVs; frames from the MP4s or the rgb_frames tars.

Frame numbers in the annotations are 1-based on a nominal grid (60 fps for EPIC-55 videos such
as P01_01, 50 fps for the extension, P01_101). Frame tars and folders are on that grid; the MP4s
run at their own rate (59.94 fps for most EPIC-55 videos), so annotation frame n is converted
to time t = (n - 1) / grid_fps and read as video frame round(t * video_fps) by seeking.

A shard's clips are sorted by video: one reader stays open per video, and the targets of every
planned clip of that video are decoded in ascending order in shared forward passes (see
`VideoReader`); a frame decoded for a later clip waits in a small cache until that clip asks.
"""

from __future__ import annotations

import codecs
import contextlib
import csv
import io
import os
import posixpath
import tarfile
from collections import Counter
from collections.abc import Iterator

from .. import fs
from ..config.recipe import EpicKitchensConfig
from ..errors import ClipError
from ..media import VideoReader, check_header, decode_image, read_image_files, square_bgr, to_bgr
from ..types import Clip, Frame
from .base import ChoosePositions, Source, SourceError, clip_path

_FRAME = "frame_{:010d}.jpg"  # rgb_frames/<video>/frame_0000000001.jpg, numbered from 1
COLUMNS = [
    "narration_id", "participant_id", "video_id", "narration_timestamp", "start_timestamp", "stop_timestamp",
    "start_frame", "stop_frame", "narration", "verb", "verb_class", "noun", "noun_class", "all_nouns",
    "all_noun_classes",
]


def _csv_text(path: str) -> str:
    """The annotation CSV's text: UTF-8, with or without the BOM Excel writes (it would glue onto
    `narration_id`), or UTF-16 when it starts with a UTF-16 BOM (Excel's "Unicode text").

    Raises:
        SourceError: not readable, or not UTF-8 (naming the line and byte offset of the first bad byte).
    """
    try:
        raw = fs.read_bytes(path)
    except OSError as e:
        raise SourceError(f"{path}: {e.strerror or e}") from e
    except fs.RemoteReadError as e:  # the store kept failing: the build cannot plan without it
        raise SourceError(str(e)) from e
    encoding = "utf-16" if raw[:2] in (codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE) else "utf-8-sig"
    try:
        return raw.decode(encoding)
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise SourceError(f"{path}: line {line} (byte {e.start}): not {encoding.removesuffix('-sig').upper()} text "
                          f"({e.reason}); save the CSV as UTF-8") from e


def grid_fps(video_id: str) -> int:
    """Annotation frame grid: 50 fps for the extension's three-digit video ids, 60 for EPIC-55."""
    return 50 if len(video_id.split("_")[-1]) == 3 else 60


class _TarFrames:
    """Member lookup of one frame tar, kept open while consecutive clips use the same video."""

    def __init__(self, path: str):
        self.path = path
        try:
            # a file object: a remote tar is read by ranges (member headers, then the members asked for)
            self.tar = tarfile.open(fileobj=fs.open_input(path))  # noqa: SIM115 - open across the video's clips
            self.members = {os.path.basename(m.name): m for m in self.tar.getmembers() if m.isfile()}
        except (tarfile.TarError, OSError, EOFError) as e:
            raise ClipError("unreadable_frames", f"{path}: {e}") from e

    def read(self, name: str):
        member = self.members.get(name)
        if member is None:
            raise ClipError("frame_out_of_range", f"{self.path}: no member {name}")
        try:
            f = self.tar.extractfile(member)  # a remote tar: its header checked before the member's body is fetched
            check_header(f"{self.path}:{name}", head := f.read(fs.HEAD_BYTES))
            data = head + f.read()
        except (tarfile.TarError, OSError) as e:
            raise ClipError("unreadable_frames", f"{self.path}:{name}: {e}") from e
        return decode_image(data, f"{self.path}:{name}")


# Decoded frames held for later clips of the same video (1080p: ~3 MB each); beyond this a
# later clip's frame is decoded again when it is read.
_MAX_CACHED_FRAMES = 64


class _SharedVideo:
    """One open video and the frames that the planned clips of a shard still need from it."""

    def __init__(self, path: str, planned: list[tuple[Clip, ChoosePositions]]):
        self.reader = VideoReader(path)
        self.pending: Counter[int] = Counter()  # target -> reads still to come
        for clip, choose in planned:
            self.pending.update(set(_video_targets(clip, choose, self.reader.fps)))
        self.cache: dict = {}

    def read(self, targets: list[int]) -> dict[int, object]:
        wanted = set(targets)
        missing = wanted - self.cache.keys()
        if missing:
            # every planned target up to the furthest one asked for rides along in the same pass
            top = max(missing)
            ahead = sorted(t for t in self.pending if t <= top and t not in wanted and t not in self.cache)
            ahead = ahead[: max(0, _MAX_CACHED_FRAMES - len(self.cache))]
            try:
                self.cache.update(self.reader.frames_at(sorted(missing | set(ahead))))
            except ClipError:
                if not ahead:
                    raise
                # a later clip's frame failed: this clip's own frames decide its fate
                self.cache.update(self.reader.frames_at(sorted(missing)))
        out = {t: self.cache[t] for t in wanted}
        for t in wanted:
            self.pending[t] -= 1
            if self.pending[t] <= 0:
                del self.pending[t]
                self.cache.pop(t, None)
        return out

    def close(self) -> None:
        self.reader.close()


def _video_targets(clip: Clip, choose: ChoosePositions, fps: float) -> list[int]:
    start, stop = clip.meta["start_frame"], clip.meta["stop_frame"]
    grid = grid_fps(clip.meta["video_id"])
    return [round((start + p - 1) / grid * fps) for p in choose(stop - start + 1)]


class EpicKitchensSource(Source, config=EpicKitchensConfig, dataset="EPIC-KITCHENS-100",
                         license="CC-BY-NC-4.0"):

    def __init__(self, cfg):
        super().__init__(cfg)
        self._tar: _TarFrames | None = None
        self._video: _SharedVideo | None = None
        self._planned: dict[str, list[tuple[Clip, ChoosePositions]]] = {}

    def plan(self, clips: list[tuple[Clip, ChoosePositions]]) -> None:
        self._planned = {}
        for clip, choose in clips:
            self._planned.setdefault(clip.meta.get("video_id", ""), []).append((clip, choose))
        if self._video is not None:  # a new shard: nothing pending from the last one is read now
            self._video.close()
            self._video = None

    def _shared_video(self, path: str, video_id: str) -> _SharedVideo:
        if self._video is None or self._video.reader.path != path or self._video.reader.failed:
            if self._video is not None:
                self._video.close()
                self._video = None
            self._video = _SharedVideo(path, self._planned.get(video_id, []))
        return self._video

    def list_clips(self) -> Iterator[Clip]:
        files = self.cfg.annotations if isinstance(self.cfg.annotations, list) else [self.cfg.annotations]
        keep = set(self.cfg.participants) if self.cfg.participants else None
        clips = []
        for path in files:
            clips.extend(self._read_csv(path, keep))
        clips.sort(key=lambda c: (c.meta.get("video_id", ""), c.meta.get("start_frame", 0), c.clip_id))
        if fs.lists_every_name(self.cfg.media):
            self._find_media([c for c in clips if c.reject is None])
        return iter(clips)

    def _find_media(self, clips: list[Clip]) -> None:
        """Remote media: every participant's videos/ and rgb_frames/ (those `frames_from` reads)
        listed once, together, and each clip's media found in those listings now (`meta["media"]`:
        kind, path, info), so that no shard looks it up again."""
        mode = self.cfg.frames_from
        subs = [sub for sub, reads in (("videos", ("auto", "video")), ("rgb_frames", ("auto", "rgb_frames")))
                if mode in reads]
        folders = set()
        for clip in clips:
            for sub in subs:
                with contextlib.suppress(ClipError):  # a participant id leading out of the root: its read says so
                    folders.add(clip_path(self.cfg.media, f"{clip.meta['participant_id']}/{sub}", clip.meta["row"]))
        with fs.remembering():
            try:
                fs.listed(*folders)
                for clip in clips:
                    try:
                        kind, path = self._media(clip)
                    except ClipError:
                        continue  # missing: the shard's read looks again, and says so
                    clip.meta["media"] = (kind, path, None if kind == "folder" else fs.info(path))
            except fs.RemoteReadError:
                return  # the store failed a listing: each shard looks its clips up itself, and records what fails

    def _read_csv(self, path: str, keep: set[str] | None) -> list[Clip]:
        reader = csv.DictReader(io.StringIO(_csv_text(path), newline=""))
        try:
            header = reader.fieldnames or []
            missing = [c for c in COLUMNS if c not in header]
            if missing:
                raise SourceError(
                    f"{path}: not an EPIC-KITCHENS-100 annotation CSV, missing columns {missing} "
                    f"(expected the 15 columns {','.join(COLUMNS)})"
                )
            clips = []
            for row in reader:
                line = reader.line_num
                if keep is not None and row["participant_id"] not in keep:
                    continue
                clips.append(self._clip_from_row(row, f"{os.path.basename(path)}:{line}"))
        except csv.Error as e:  # e.g. a field over csv's 128 KiB limit: no narration is that long
            raise SourceError(f"{path}: line {reader.line_num + 1}: not a readable CSV row ({e})") from e
        if reader.line_num <= 1:
            raise SourceError(f"{path}: the CSV has a header and no annotation rows")
        return clips

    def _clip_from_row(self, row: dict, where: str) -> Clip:
        pid, vid = row.get("participant_id") or "", row.get("video_id") or ""
        clip = Clip(
            source=self.kind,
            clip_id=row.get("narration_id") or f"<{where}>",
            media_path=f"{pid}/videos/{vid}.MP4",
            text=(row.get("narration") or "").strip(),
            meta={"video_id": vid, "participant_id": pid, "row": where},
        )
        try:
            start, stop = int(row["start_frame"]), int(row["stop_frame"])
        except (TypeError, ValueError):
            clip.reject = ("failed", "malformed_row",
                           (f"{where}: start_frame/stop_frame {row.get('start_frame')!r}/{row.get('stop_frame')!r} "
                            "are not integers"))
            return clip
        clip.meta.update(start_frame=start, stop_frame=stop)
        if not pid or not vid or not row.get("narration_id"):
            clip.reject = ("failed", "malformed_row", f"{where}: empty narration_id, participant_id or video_id")
        elif start < 1 or stop < start:
            clip.reject = ("failed", "invalid_range", f"{where}: start_frame {start}, stop_frame {stop}")
        elif not clip.text:
            clip.reject = ("skipped", "no_language", f"{where}: empty narration")
        return clip

    def _media(self, clip: Clip) -> tuple[str, str]:
        if "media" in clip.meta:  # found while planning
            kind, path, found = clip.meta["media"]
            if found is not None:
                fs.remember(path, found)
            return kind, path
        pid, vid = clip.meta["participant_id"], clip.meta["video_id"]
        root = self.cfg.media
        # participant_id and video_id come from the CSV: every place they name must stay in the root
        mp4, tar, folder = (clip_path(root, f"{pid}/{rel}", clip.meta["row"])
                            for rel in (f"videos/{vid}.MP4", f"rgb_frames/{vid}.tar", f"rgb_frames/{vid}"))
        mode = self.cfg.frames_from
        if mode in ("auto", "video"):
            fs.listed(posixpath.dirname(mp4))  # remote: one listing answers for the shard's videos
        video = next((p for p in (mp4, clip_path(root, f"{pid}/videos/{vid}.mp4", clip.meta["row"]))
                      if fs.is_file(p)), None)
        if mode in ("auto", "video") and video:
            return "video", video
        if mode in ("auto", "rgb_frames"):
            fs.listed(posixpath.dirname(tar))
            if fs.is_file(tar):
                return "tar", tar
            if fs.is_dir(folder):
                return "folder", folder
        looked = {"video": [f"{pid}/videos/{vid}.MP4"], "rgb_frames": [f"{pid}/rgb_frames/{vid}.tar", folder]}
        tried = looked.get(mode, looked["video"] + looked["rgb_frames"])
        raise ClipError("missing_media", f"{clip.meta['row']}: no media for {vid} under {root} (tried {tried})")

    def inputs(self, clip: Clip, choose: ChoosePositions) -> list[tuple[str, dict | None, bool]]:
        """The video or tar the plan found, or the chosen frames of a frame folder."""
        if "media" not in clip.meta:
            return []
        kind, path, found = clip.meta["media"]
        if kind != "folder":
            return [(path, found, True)]
        try:
            return [(frame, None, False) for frame in self._frame_files(clip, path, self._frame_numbers(clip, choose))]
        except ClipError:
            return []  # the read says so

    @staticmethod
    def _frame_numbers(clip: Clip, choose: ChoosePositions) -> list[int]:
        start, stop = clip.meta["start_frame"], clip.meta["stop_frame"]
        return [start + p for p in choose(stop - start + 1)]

    def _frame_files(self, clip: Clip, folder: str, numbers: list[int]) -> list[str]:
        """The frame files of a frame folder (each may be a symlink: it must stay in the root)."""
        rel = os.path.relpath(folder, self.cfg.media)
        return [clip_path(self.cfg.media, os.path.join(rel, _FRAME.format(n)), clip.meta["row"]) for n in numbers]

    def read_frames(self, clip: Clip, choose: ChoosePositions) -> list[Frame]:
        start, stop = clip.meta["start_frame"], clip.meta["stop_frame"]
        grid = grid_fps(clip.meta["video_id"])
        clip.meta["num_frames"] = stop - start + 1
        positions = choose(stop - start + 1)
        numbers = [start + p for p in positions]
        kind, path = self._media(clip)
        clip.media_path = os.path.relpath(path, self.cfg.media)
        if kind == "video":
            video = self._shared_video(path, clip.meta["video_id"])
            targets = [round((n - 1) / grid * video.reader.fps) for n in numbers]
            size = self.output_size
            images = {t: square_bgr(f, size) if size else to_bgr(f) for t, f in video.read(targets).items()}
            media_frames = targets
        elif kind == "tar":
            if self._tar is None or self._tar.path != path:
                self._tar = _TarFrames(path)
            images = {n: self._tar.read(_FRAME.format(n)) for n in numbers}
            media_frames = numbers
        else:  # remote frames are fetched together
            images = dict(zip(numbers, read_image_files(self._frame_files(clip, path, numbers))))
            media_frames = numbers
        return [
            Frame(position=p, frame_index=n, timestamp_s=(n - start) / grid, media_frame=m, image_bgr=images[m])
            for p, n, m in zip(positions, numbers, media_frames)
        ]
