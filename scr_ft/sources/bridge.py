"""BridgeData V2 raw release: .../traj_group*/traj*/images0/im_<k>.jpg + lang.txt.

A clip is one trajectory's camera folder in numeric order (im_10 after im_9); the caption is the
first line of lang.txt, and a trajectory without one is skipped (`no_language`). The pickles
beside the images (obs_dict.pkl, policy_out.pkl, agent_data.pkl) are never opened.
"""

from __future__ import annotations

import io
import os
import re
from collections.abc import Iterator

from .. import fs
from ..config.recipe import BridgeConfig
from ..errors import ClipError
from ..media import read_image_files
from ..types import Clip, Frame
from .base import ChoosePositions, Source, SourceError, clip_path, walk_inside

BRIDGE_FPS = 5.0  # the raw release is recorded at 5 Hz
_IMAGE = re.compile(r"im_(\d+)\.(?:jpg|jpeg|png)$", re.IGNORECASE)
_CAMERA = re.compile(r"^images?_?\d+$")  # images0..images4 (raw release), image_3 (RLDS ports)
_SESSION = re.compile(r"^\d{4}-\d{2}-\d{2}_\d{2}-\d{2}-\d{2}$")  # one collection session's folder


class BridgeSource(Source, config=BridgeConfig, dataset="BridgeData-V2", license="CC-BY-4.0"):

    def list_clips(self) -> Iterator[Clip]:
        clips = list(self._walk())
        # every trajectory's caption, fetched together (remote: concurrently)
        captioned = [c for c in clips if c.reject is None]
        for clip, data in zip(captioned, fs.read_each([c.meta.pop("lang") for c in captioned])):
            self._caption(clip, data)
        return iter(clips)

    def _walk(self) -> Iterator[Clip]:
        root, camera = self.cfg.media, self.cfg.camera
        found, other_cameras, last = 0, set(), None
        for dirpath, dirnames, filenames in walk_inside(root, self._enter, self._listed_whole):
            if last is not None and dirpath == fs.join(last[0], camera):  # remote: the listing a read would make
                last[1].meta["images"] = filenames
                continue
            rel = os.path.relpath(dirpath, root)
            if dirnames is None:  # a linked folder that leads out of the root
                detail = f"{rel}: a link to {os.path.realpath(dirpath)}, outside the source root {os.path.realpath(root)}"
                yield Clip(self.kind, rel, rel, "", {}, reject=("failed", "path_escape", f"{detail}; not read"))
                continue
            dirnames = [d for d in dirnames if "lmdb" not in d]
            trajectory = self._trajectory(dirpath, dirnames, filenames)
            if trajectory:
                found += 1
                clip = self._clip(dirpath, rel)
                last = (dirpath, clip)
                yield clip
            elif trajectory is not None:  # a trajectory without this camera: say so
                cameras = [d for d in dirnames if _CAMERA.match(d)]
                other_cameras.update(cameras)
                clip = Clip(self.kind, rel, f"{rel}/{camera}", "", {})
                clip.reject = ("skipped", "missing_camera",
                               f"{rel}: no {camera}/ (has {', '.join(cameras) or 'no camera folder'})")
                yield clip
        if not found:
            have = ", ".join(sorted(other_cameras)) or "none"
            raise SourceError(f"{root}: no trajectory has camera {camera!r} (camera folders found: {have}); "
                              "set the source's camera:")

    def _trajectory(self, dirpath: str, dirnames: list[str], filenames: list[str]) -> bool | None:
        """True: a trajectory folder with the recipe's camera; False: a trajectory without it (other
        cameras, or only lang.txt); None: not a trajectory, walked on."""
        if not os.path.basename(dirpath).startswith("traj"):
            return None
        if self.cfg.camera in dirnames:
            return True
        return False if any(_CAMERA.match(d) for d in dirnames) or "lang.txt" in filenames else None

    def _enter(self, dirpath: str, dirnames: list[str], filenames: list[str]) -> list[str]:
        """The folders the walk enters: no lmdb folder, and below a trajectory none but, in an object
        store, the recipe's camera (listed with the rest of the tree, concurrently, instead of once per
        clip by the shard that reads it)."""
        dirnames = [d for d in dirnames if "lmdb" not in d]
        trajectory = self._trajectory(dirpath, dirnames, filenames)
        if trajectory is None:
            return dirnames
        return [self.cfg.camera] if trajectory and fs.lists_every_name(dirpath) else []

    @staticmethod
    def _listed_whole(dirpath: str) -> bool:
        """A collection session (`<YYYY-MM-DD_HH-MM-SS>/raw/traj_group0/...`) or a trajectory group
        is listed in one flat listing of its keys (camera folders, lang.txt, pickles: a page of
        keys per few trajectories) instead of one listing per folder level and per trajectory."""
        name = os.path.basename(dirpath.rstrip("/"))
        return name.startswith("traj") or bool(_SESSION.match(name))

    def _clip(self, traj_dir: str, rel: str) -> Clip:
        """The trajectory's clip, its caption still to read from `meta["lang"]` (or rejected)."""
        clip = Clip(self.kind, rel, f"{rel}/{self.cfg.camera}", "", {})
        try:  # lang.txt may be a symlink: its target must stay in the root like the images'
            clip.meta["lang"] = clip_path(self.cfg.media, f"{rel}/lang.txt", rel)
        except ClipError as e:
            clip.reject = ("failed", e.reason, e.detail)
        return clip

    @staticmethod
    def _caption(clip: Clip, data: bytes | Exception) -> None:
        """The first line of lang.txt (one GET, no lookup first), as text mode reads it (any newline
        convention)."""
        if isinstance(data, (FileNotFoundError, IsADirectoryError, NotADirectoryError)):
            data = b""
        elif isinstance(data, fs.RemoteReadError):  # the store failed, not the data: a later --resume reads it again
            clip.reject = ("failed", "remote_read", str(data))
            return
        elif isinstance(data, Exception):
            raise data
        clip.text = io.StringIO(data.decode("utf-8", errors="replace"), newline=None).readline().strip()
        if not clip.text:
            clip.reject = ("skipped", "no_language", f"{clip.clip_id}: no lang.txt or an empty first line")

    def inputs(self, clip: Clip, choose: ChoosePositions) -> list[tuple[str, dict | None, bool]]:
        if "images" not in clip.meta:  # not listed by the plan: the read lists the folder
            return []
        try:
            return [(path, None, False) for path in self._chosen(clip, choose)[2]]
        except ClipError:
            return []  # the read says so

    def _chosen(self, clip: Clip, choose: ChoosePositions) -> tuple[list[tuple[int, str]], list[int], list[str]]:
        """The camera folder's images in numeric order, the chosen positions, and their paths."""
        folder = clip_path(self.cfg.media, clip.media_path, clip.clip_id)  # the camera folder may be a symlink
        try:
            names = clip.meta["images"] if "images" in clip.meta else fs.listdir(folder)  # listed by the plan
        except OSError as e:
            raise ClipError("missing_media", f"{folder}: {e.strerror}") from e
        numbered = sorted((int(m.group(1)), name) for name in names if (m := _IMAGE.match(name)))
        if not numbered:
            raise ClipError("missing_media", f"{folder}: no im_<k>.jpg images")
        positions = choose(len(numbered))
        paths = [clip_path(self.cfg.media, f"{clip.media_path}/{numbered[p][1]}", clip.clip_id) for p in positions]
        return numbered, positions, paths

    def read_frames(self, clip: Clip, choose: ChoosePositions) -> list[Frame]:
        numbered, positions, paths = self._chosen(clip, choose)
        clip.meta["num_frames"] = len(numbered)
        # fetched together (remote: concurrently), decoded in order, each error raised where it belongs
        return [Frame(position=p, frame_index=p, timestamp_s=p / BRIDGE_FPS, media_frame=numbered[p][0], image_bgr=img)
                for p, img in zip(positions, read_image_files(paths))]
