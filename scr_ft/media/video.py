"""Frame-exact video reads with OpenCV's FFmpeg backend.

Seeking uses CAP_PROP_POS_FRAMES: OpenCV seeks to the previous keyframe and decodes forward to
the exact frame. The tests check this on H.264 with B-frames (MP4), HEVC, VP8 and VP9 (WebM)
fixtures whose pixels encode their frame index; `bench/build_dataset.py` measures it against
decoding every frame. Nearby targets are reached by decoding forward instead of seeking.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from ..errors import ClipError

# Decoding forward beats a seek (keyframe + decode) when the target is this close.
_FORWARD_GAP = 24


class VideoReader:
    def __init__(self, path: str):
        self.path = path
        if not os.path.isfile(path):
            raise ClipError("missing_media", f"{path}: no such file")
        self._cap = cv2.VideoCapture(path, cv2.CAP_FFMPEG)
        if not self._cap.isOpened():
            raise ClipError("unreadable_video", f"{path}: cannot open (truncated or not a video)")
        self.fps = float(self._cap.get(cv2.CAP_PROP_FPS))
        # For MP4 this is the container's count; for WebM it is derived from the duration.
        self.reported_frames = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self._next = 0  # index of the frame the next read() returns

    def close(self) -> None:
        self._cap.release()

    def __enter__(self) -> VideoReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def read_at(self, indices: list[int]) -> dict[int, np.ndarray]:
        """Frames at the given 0-based indices (any order). Missing frames raise ClipError."""
        out: dict[int, np.ndarray] = {}
        for index in sorted(set(indices)):
            if index < 0 or (self.reported_frames > 0 and index >= self.reported_frames):
                raise ClipError(
                    "frame_out_of_range", f"{self.path}: frame {index} outside 0..{self.reported_frames - 1}"
                )
            if not (self._next <= index <= self._next + _FORWARD_GAP):
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, index)
                self._next = index
            while self._next < index:
                if not self._cap.grab():
                    raise ClipError("decode_failed", f"{self.path}: stream ended at frame {self._next}")
                self._next += 1
            ok, frame = self._cap.read()
            if not ok:
                raise ClipError("decode_failed", f"{self.path}: cannot decode frame {index}")
            self._next += 1
            out[index] = frame
        return out

    def read_all(self) -> list[np.ndarray]:
        """Every frame from the start, in order."""
        self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
        frames = []
        while True:
            ok, frame = self._cap.read()
            if not ok:
                break
            frames.append(frame)
        self._next = len(frames)
        return frames
