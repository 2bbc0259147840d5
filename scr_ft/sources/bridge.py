"""BridgeData V2 raw release: .../traj_group*/traj*/images0/im_<k>.jpg + lang.txt.

A clip is one trajectory's camera folder in numeric order (im_10 after im_9); the caption is the
first line of lang.txt, and a trajectory without one is skipped (`no_language`). The pickles
beside the images (obs_dict.pkl, policy_out.pkl, agent_data.pkl) are never opened.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator

from ..errors import ClipError
from ..media import read_image_file
from ..types import Clip, Frame
from .base import ChoosePositions, Source

BRIDGE_FPS = 5.0  # the raw release is recorded at 5 Hz
_IMAGE = re.compile(r"im_(\d+)\.(?:jpg|jpeg|png)$", re.IGNORECASE)


class BridgeSource(Source):
    kind = "bridge_v2"

    def list_clips(self) -> Iterator[Clip]:
        root, camera = self.cfg.media, self.cfg.camera
        for dirpath, dirnames, _ in os.walk(root):
            dirnames.sort()
            dirnames[:] = [d for d in dirnames if "lmdb" not in d]
            if camera in dirnames and os.path.basename(dirpath).startswith("traj"):
                dirnames.clear()  # a trajectory: do not descend into its image folders
                rel = os.path.relpath(dirpath, root)
                yield self._clip(dirpath, rel)

    def _clip(self, traj_dir: str, rel: str) -> Clip:
        clip = Clip(self.kind, rel, f"{rel}/{self.cfg.camera}", "", {})
        lang = os.path.join(traj_dir, "lang.txt")
        text = ""
        if os.path.isfile(lang):
            with open(lang, encoding="utf-8", errors="replace") as f:
                text = f.readline().strip()
        clip.text = text
        if not text:
            clip.reject = ("skipped", "no_language", f"{rel}: no lang.txt or an empty first line")
        return clip

    def read_frames(self, clip: Clip, choose: ChoosePositions) -> list[Frame]:
        folder = os.path.join(self.cfg.media, clip.media_path)
        try:
            names = os.listdir(folder)
        except OSError as e:
            raise ClipError("missing_media", f"{folder}: {e.strerror}") from e
        numbered = sorted((int(m.group(1)), name) for name in names if (m := _IMAGE.match(name)))
        if not numbered:
            raise ClipError("missing_media", f"{folder}: no im_<k>.jpg images")
        clip.meta["num_frames"] = len(numbered)
        return [
            Frame(position=p, frame_index=p, timestamp_s=p / BRIDGE_FPS, media_frame=numbered[p][0],
                  image_bgr=read_image_file(os.path.join(folder, numbered[p][1])))
            for p in choose(len(numbered))
        ]
