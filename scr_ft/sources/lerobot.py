"""LeRobot datasets (local roots): one clip per episode and camera, captioned with the episode's task.

Two on-disk formats, told apart by `codebase_version` in meta/info.json:
  - v3.0 (lerobot 0.4.x): read through the `lerobot` package - `LeRobotDatasetMetadata` for the
    episodes, tasks and file templates, `decode_video_frames(..., backend="pyav")` for the frames.
    Episodes share video files: a frame lives at `videos/<key>/from_timestamp + timestamp`.
    Needs `pip install 'scr-ft[lerobot]'`.
  - v2.1 (lerobot 0.3.x, which 0.4.x refuses): read from its files directly - meta/info.json,
    meta/episodes.jsonl, meta/tasks.jsonl, one parquet and one MP4 per episode. Frames are decoded
    with lerobot's pyav decoder when lerobot is installed, else with scr-ft's OpenCV reader (which
    needs an OpenCV whose FFmpeg decodes the videos' codec: AV1 for lerobot's defaults - the
    opencv-python-headless 5.x wheels do, 4.12 does not). `python -m lerobot.datasets.v30.convert_dataset_v21_to_v30` converts
    v2.1 to v3.0 if you prefer one path.
Hub downloads are never attempted: HF_HUB_OFFLINE=1 is set before lerobot is imported, and a root
missing its files fails the build naming what is missing.

A clip's frames are the episode's rows of the data parquet, in `frame_index` order; each is read
at its own `timestamp`. `frame_index` is the lerobot frame_index, `media_frame` the frame number in
the video file (v3.0: the episode's offset in the shared file plus its position), `timestamp_s`
the row's timestamp; `stream` is the camera key and `episode_index` the episode.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from typing import Any

import numpy as np

from .. import fs
from ..config.recipe import LeRobotConfig
from ..errors import ClipError
from ..types import Clip, Frame
from .base import ChoosePositions, Source, SourceError, clip_path, read_json

EXTRA = "pip install 'scr-ft[lerobot]'"
TOLERANCE_S = 1e-4  # lerobot's own default: a frame must sit this close to its row's timestamp


def _require_lerobot(why: str):
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # a local root must never turn into a hub download
    try:
        import lerobot
    except ImportError as e:
        raise ImportError(f"{why} needs the lerobot package: {EXTRA} (it pins torch < 2.11 and av < 16, "
                          "so it usually lives in its own environment: bash scripts/setup_lerobot_env.sh)") from e
    return lerobot


def _have_lerobot() -> bool:
    try:
        _require_lerobot("")
    except ImportError:
        return False
    return True


def _read_json(path: str) -> Any:
    return read_json(path, "not a LeRobot dataset root")


def _read_jsonl(path: str) -> list[dict]:
    try:
        text = fs.read_bytes(path).decode("utf-8")
    except FileNotFoundError as e:
        raise SourceError(f"{path}: missing (a v2.1 dataset lists its episodes there)") from e
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise SourceError(f"{path}:{n}: not valid JSON ({e})") from e
    return rows


def _task_text(tasks: Any) -> str:
    """An episode's caption text: its task, or its tasks joined with '; ' when it has several."""
    if isinstance(tasks, str):
        return tasks.strip()
    return "; ".join(str(t).strip() for t in (tasks or []) if str(t).strip())


def _card_license(path: str) -> str | None:
    """`license:` of a Hub dataset card's YAML front matter (None when there is no card or field)."""
    import yaml

    try:
        text = fs.read_bytes(path).decode("utf-8")
    except (OSError, UnicodeDecodeError):
        return None
    if not text.startswith("---"):
        return None
    try:
        meta = yaml.safe_load(text[3:].split("\n---", 1)[0])
    except yaml.YAMLError:
        return None
    value = meta.get("license") if isinstance(meta, dict) else None
    if isinstance(value, list):  # the Hub allows a list
        value = " AND ".join(map(str, value))
    return _spdx_case(str(value)) if value else None


def _spdx_case(hub: str) -> str:
    """The Hub writes ids in lower case (apache-2.0, cc-by-nc-4.0); rows record SPDX's spelling."""
    known = {"apache-2.0": "Apache-2.0", "mit": "MIT"}
    if hub.lower() in known:
        return known[hub.lower()]
    return hub.upper() if hub.lower().startswith("cc") else hub


class LeRobotSource(Source, config=LeRobotConfig, dataset="LeRobot"):

    def __init__(self, cfg):
        super().__init__(cfg)
        self.root = cfg.media
        self.info = _read_json(os.path.join(self.root, "meta", "info.json"))
        version = str(self.info.get("codebase_version", ""))
        if version.startswith("v3."):
            self.format = "v3"
            if fs.is_remote(self.root):
                raise SourceError(f"{self.root}: a LeRobot {version} dataset is read through lerobot, which reads "
                                  "local roots only; copy it to a local folder (v2.1 roots are read remotely)")
            _require_lerobot(f"{self.root}: a LeRobot {version} dataset")
        elif version.startswith("v2."):
            self.format = "v2"
        else:
            raise SourceError(f"{self.root}/meta/info.json: codebase_version {version!r}; scr-ft reads v3.0 and v2.1")
        self.fps = float(self.info.get("fps") or 0)
        if self.fps <= 0:
            raise SourceError(f"{self.root}/meta/info.json: no positive fps")
        features = self.info.get("features") or {}
        videos = [k for k, f in features.items() if isinstance(f, dict) and f.get("dtype") == "video"]
        if cfg.cameras is not None:
            self.cameras = list(cfg.cameras)
        else:
            first = [k for k in videos if k.startswith("observation.images.")] or videos
            self.cameras = first[:1]
        wrong = [c for c in self.cameras if c not in videos]
        if wrong or not self.cameras:
            images = [k for k, f in features.items() if isinstance(f, dict) and f.get("dtype") == "image"]
            hint = f"; image (not video) features are not read: {images}" if images else ""
            raise SourceError(f"{self.root}: cameras {wrong or '(none found)'} are not video features of this dataset "
                              f"(video features: {videos}){hint}")
        self._meta = None
        self._rows_cache: tuple[str, Any] | None = None

    def terms(self) -> dict[str, str | None]:
        """The dataset's own terms: `license` in meta/info.json, else the `license:` of its dataset
        card's front matter (README.md, where the Hub keeps it); the recipe's `license` wins."""
        name = self.cfg.repo_id or os.path.basename(os.path.normpath(self.root))
        license = self.cfg.license or self.info.get("license") or _card_license(os.path.join(self.root, "README.md"))
        return {"dataset": self.cfg.dataset or name,
                "dataset_release": self.cfg.release or str(self.info.get("codebase_version") or "") or None,
                "license": str(license) if license else None}

    # ---- episodes -----------------------------------------------------------------------------

    def _metadata(self):
        if self._meta is None:
            from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

            repo_id = self.cfg.repo_id or f"local/{os.path.basename(os.path.normpath(self.root))}"
            try:
                self._meta = LeRobotDatasetMetadata(repo_id, root=self.root)
            except Exception as e:  # lerobot raises hub/offline errors when meta/ files are missing
                raise SourceError(f"{self.root}: lerobot cannot read this dataset's metadata offline "
                                  f"({type(e).__name__}: {e}); is the root complete (meta/tasks.parquet, "
                                  "meta/episodes/...)?") from e
        return self._meta

    def _episodes(self) -> Iterator[dict]:
        """{episode_index, tasks, length, ...} per episode, in episode order."""
        if self.format == "v3":
            episodes = self._metadata().episodes
            rows = episodes.to_list() if hasattr(episodes, "to_list") else list(episodes)
        else:
            rows = _read_jsonl(os.path.join(self.root, "meta", "episodes.jsonl"))
        return iter(sorted(rows, key=lambda r: int(r.get("episode_index", -1))))

    def list_clips(self) -> Iterator[Clip]:
        keep = set(self.cfg.episodes) if self.cfg.episodes is not None else None
        for ep in self._episodes():
            index = int(ep["episode_index"])
            if keep is not None and index not in keep:
                continue
            text = _task_text(ep.get("tasks"))
            for camera in self.cameras:
                clip_id = f"episode_{index:06d}/{camera}"
                clip = Clip(self.kind, clip_id, self._video_path(ep, camera), text,
                            {"episode_index": index, "camera": camera, "length": int(ep.get("length") or 0),
                             "from_timestamp": float(ep.get(f"videos/{camera}/from_timestamp") or 0.0),
                             "data_path": self._data_path(ep)})
                if not text:
                    clip.reject = ("skipped", "no_language", f"{clip_id}: the episode has no task")
                yield clip

    def _chunk(self, index: int) -> int:
        return index // int(self.info.get("chunks_size") or 1000)

    def _fill(self, key: str, **fields) -> str:
        """meta/info.json's `key` template (data_path, video_path) filled in; where the result
        points is checked when it is read (see `clip_path`)."""
        template = self.info.get(key)
        if not isinstance(template, str) or not template:
            raise SourceError(f"{self.root}/meta/info.json: no {key} template")
        try:
            return template.format(**fields)
        except (KeyError, IndexError, ValueError, AttributeError) as e:
            raise SourceError(f"{self.root}/meta/info.json: {key} {template!r} does not fill in from "
                              f"{sorted(fields)} ({type(e).__name__}: {e})") from e

    def _data_path(self, ep: dict) -> str:
        if self.format == "v3":
            return self._fill("data_path", chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])
        index = int(ep["episode_index"])
        return self._fill("data_path", episode_chunk=self._chunk(index), episode_index=index)

    def _video_path(self, ep: dict, camera: str) -> str:
        if self.format == "v3":
            return self._fill("video_path", video_key=camera, chunk_index=ep[f"videos/{camera}/chunk_index"],
                              file_index=ep[f"videos/{camera}/file_index"])
        index = int(ep["episode_index"])
        return self._fill("video_path", episode_chunk=self._chunk(index), video_key=camera, episode_index=index)

    # ---- frames -------------------------------------------------------------------------------

    def _episode_rows(self, clip: Clip) -> tuple[list[int], list[float]]:
        """(frame_index, timestamp) of the episode's rows in the data parquet, in frame order."""
        import pyarrow.parquet as pq

        # data_path and video_path come from meta/info.json's templates: they must stay in the root
        path = clip_path(self.root, clip.meta["data_path"], clip.clip_id)
        if self._rows_cache is None or self._rows_cache[0] != path:
            try:
                table = pq.read_table(fs.open_input(path) if fs.is_remote(path) else path,
                                      columns=["episode_index", "frame_index", "timestamp"])
            except FileNotFoundError as e:
                raise ClipError("missing_media", f"{path}: no such file") from e
            except Exception as e:  # a damaged parquet
                raise ClipError("unreadable_data", f"{path}: {type(e).__name__}: {e}") from e
            self._rows_cache = (path, table.to_pydict())
        cols = self._rows_cache[1]
        ep = clip.meta["episode_index"]
        rows = sorted((f, t) for e, f, t in zip(cols["episode_index"], cols["frame_index"], cols["timestamp"]) if e == ep)
        return [f for f, _ in rows], [float(t) for _, t in rows]

    def read_frames(self, clip: Clip, choose: ChoosePositions) -> list[Frame]:
        frame_numbers, timestamps = self._episode_rows(clip)
        if not frame_numbers:
            raise ClipError("no_frames", f"{clip.meta['data_path']}: no rows of episode {clip.meta['episode_index']}")
        if clip.meta["length"] and clip.meta["length"] != len(frame_numbers):
            raise ClipError("length_mismatch", f"{clip.clip_id}: metadata says {clip.meta['length']} frames, "
                                               f"{clip.meta['data_path']} holds {len(frame_numbers)}")
        clip.meta["num_frames"] = len(frame_numbers)
        positions = choose(len(frame_numbers))
        video = clip_path(self.root, clip.media_path, clip.clip_id)
        if not fs.is_file(video):
            raise ClipError("missing_media", f"{video}: no such file")
        offset = clip.meta["from_timestamp"]
        at = [offset + timestamps[p] for p in positions]
        images = self._decode(video, at)
        clip.meta["provenance"] = {"stream": clip.meta["camera"], "episode_index": clip.meta["episode_index"]}
        return [
            Frame(position=p, frame_index=frame_numbers[p], timestamp_s=timestamps[p],
                  media_frame=round(t * self.fps), image_bgr=img)
            for p, t, img in zip(positions, at, images)
        ]

    def _decode(self, video: str, at: list[float]) -> list[np.ndarray]:
        if self.format == "v3" or _have_lerobot():
            import torch
            from lerobot.datasets.video_utils import decode_video_frames

            from ..media.video import check_video_pixels

            check_video_pixels(video)  # lerobot decodes whatever size the header declares
            try:
                # lerobot opens a file name: a remote video is read from the local cache
                frames = decode_video_frames(fs.local_copy(video), at, TOLERANCE_S, backend="pyav")
            except AssertionError as e:  # lerobot's check that every timestamp found its frame
                raise ClipError("frame_out_of_range", f"{video}: {str(e).splitlines()[0]}") from e
            except Exception as e:  # a damaged or truncated video
                raise ClipError("decode_failed", f"{video}: {type(e).__name__}: {e}") from e
            rgb = (frames.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
            return [np.ascontiguousarray(img[..., ::-1]) for img in rgb]
        from ..media import VideoReader

        with VideoReader(video) as reader:
            fps = reader.fps or self.fps
            targets = [round(t * fps) for t in at]
            got = reader.read_at(targets)
        return [got[t] for t in targets]


__all__ = ["LeRobotSource"]
