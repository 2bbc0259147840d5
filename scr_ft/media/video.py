"""Frame-exact video reads with PyAV, decoding only what the targets need.

Frame i is the one presented at `start_time + i / fps` (constant frame rate, as camera files and
the datasets' videos are); frames are matched by their presentation timestamp, never by counting
from an unknown seek point, so B-frames, open GOPs and edit lists do not shift the index.

`read_at` decodes its targets in ascending order. To reach the next target it decodes forward
from where the decoder stands, unless a keyframe lies after that point and at or before the
target: then it seeks to that keyframe (the latest one at or before the target) and decodes
from there. So each target costs at most the frames from its keyframe, and close targets (the
4 frames of one narration, overlapping segments) share one pass. Keyframes are looked up in a
second, demux-only handle of the same file, since a seek on the decoding handle flushes the
decoder. The tests check exactness on H.264 with B-frames, HEVC, VP8 and VP9 at 59.94, 50 and
12 fps; `bench/build_dataset.py` measures the speed against decoding every frame and against a
plain keyframe-seek reader, and against OpenCV's CAP_PROP_POS_FRAMES seek, which PyAV replaces
because OpenCV lands on a keyframe before target-16 and decodes ~2x the frames it needs.

Between targets, H.264 and HEVC frames that no other frame references are not decoded at all:
each packet is sent with the decoder's skip_frame at NONREF unless its presentation timestamp is
a target, so what comes out is still identified by its pts and a target is never skipped (a
skipped target would show up as "frame missing", never as a wrong frame). A target whose packet
already went by under NONREF (read ahead of a later call) is read again from its keyframe. VP8
and VP9 are decoded whole: nearly all of their frames are references.

Decoding is single-threaded by default: a build runs one worker per core, and frame threads
add a pipeline of frames to drain after every seek.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Self

import av
import cv2
import numpy as np

from .. import fs
from ..errors import ClipError
from .image import check_pixels

_AV_ERRORS = (av.error.FFmpegError, OSError, ValueError)
# decoders whose NONREF skip drops only frames that no other frame references
_SKIP_NONREF_CODECS = ("h264", "hevc")


def to_bgr(frame: av.VideoFrame) -> np.ndarray:
    """HxWx3 uint8 BGR (OpenCV's order) of a decoded frame."""
    return frame.to_ndarray(format="bgr24")


def _plane(frame: av.VideoFrame, i: int, height: int, width: int) -> np.ndarray:
    plane = frame.planes[i]
    return np.frombuffer(plane, np.uint8).reshape(-1, plane.line_size)[:height, :width]


def square_bgr(frame: av.VideoFrame, size: int) -> np.ndarray:
    """The frame's centre square resized to `size`, as BGR: what `resize_center_crop(to_bgr(f))` gives.

    For 4:2:0 frames the crop and resize happen on the Y, U and V planes before the colour
    conversion, so a 1080p frame is converted at `size` x `size` instead of 1920 x 1080: the
    conversion and resize of a 1080p frame otherwise cost about as much as decoding it.
    """
    from .image import resize_center_crop

    w, h = frame.width, frame.height
    side = min(w, h) & ~1
    if frame.format.name not in ("yuv420p", "yuvj420p") or size % 2 or side < 2:
        return resize_center_crop(to_bgr(frame), size)
    top, left = ((h - side) // 2) & ~1, ((w - side) // 2) & ~1
    interp = cv2.INTER_AREA if side > size else cv2.INTER_CUBIC
    y = _plane(frame, 0, h, w)[top : top + side, left : left + side]
    planes = [cv2.resize(y, (size, size), interpolation=interp)]
    for i in (1, 2):
        chroma = _plane(frame, i, (h + 1) // 2, (w + 1) // 2)[top // 2 : (top + side) // 2, left // 2 : (left + side) // 2]
        planes.append(cv2.resize(chroma, (size // 2, size // 2), interpolation=interp))
    i420 = np.concatenate([p.reshape(-1) for p in planes]).reshape(size * 3 // 2, size)
    code = cv2.COLOR_YUV2BGR_I420
    return cv2.cvtColor(i420, code)


def check_video_pixels(path: str) -> None:
    """ClipError('image_too_large') when the first video stream's declared frame size exceeds the
    pixel limit; for readers other than `VideoReader` (which checks on open). A file that does not
    open is left for the decoder to report."""
    try:
        container = open_container(path, count=False)
    except _AV_ERRORS:
        return
    with container:
        if container.streams.video:
            ctx = container.streams.video[0].codec_context
            check_pixels(ctx.width, ctx.height, path)


class _RemoteInput:
    """A remote file handed to PyAV. PyAV keeps the first exception a read raises for its caller
    and prints every later one ("exception being dropped"), each of them a retried request: after
    a failed read this answers end-of-file, and `failure` keeps the error, which the reader
    raises in place of what the decoder made of the missing bytes."""

    def __init__(self, f):
        self.f, self.failure = f, None

    def read(self, n: int = -1) -> bytes:
        if self.failure is not None:
            return b""
        try:
            return self.f.read(n)
        except fs.RemoteReadError as e:
            self.failure = e
            raise
        except FileNotFoundError as e:  # deleted since it was listed (or looked up): the media is missing
            self.failure = ClipError("missing_media", f"{e}: gone while it was read")
            raise

    def seek(self, offset: int, whence: int = 0) -> int:
        return self.f.seek(offset, whence)

    def tell(self) -> int:
        return self.f.tell()

    def seekable(self) -> bool:
        return True


def _open(path: str, count: bool = True) -> tuple[av.container.InputContainer, _RemoteInput | None]:
    if not fs.is_remote(path):
        return av.open(fs.local_path(path)), None
    remote = _RemoteInput(fs.open_input(path, count))
    return av.open(remote), remote


def open_container(path: str, count: bool = True):
    """PyAV's container for a local path, or for a remote file through a ranged file object
    (scr_ft.fs): only the parts the demuxer seeks to are fetched."""
    return _open(path, count)[0]


class VideoReader:
    """One open video; reuse it for every clip of that video (reads may come in any order)."""

    def __init__(self, path: str, threads: int = 1):
        self.path = path
        if not fs.is_file(path):
            raise ClipError("missing_media", f"{path}: no such file")
        self._inputs: list[_RemoteInput] = []  # remote handles, whose read failures outrank the decoder's
        try:
            self._container = self._open(count=True)
            self._stream = self._container.streams.video[0]
        except (*_AV_ERRORS, IndexError) as e:
            if isinstance(e, FileNotFoundError) and not isinstance(e, av.error.FFmpegError):
                # not the decoder's: the remote object was deleted since it was listed or looked up
                raise ClipError("missing_media", f"{path}: gone while it was read ({e})") from e
            self._raise_remote_failure(e)
            raise ClipError("unreadable_video", f"{path}: cannot open (truncated or not a video): {e}") from e
        self._stream.codec_context.thread_count = threads
        self._skip_nonref = self._stream.codec_context.name in _SKIP_NONREF_CODECS
        stream = self._stream
        try:  # the size the stream header declares, before any frame is decoded
            check_pixels(stream.codec_context.width, stream.codec_context.height, path)
        except ClipError:
            self._container.close()
            raise
        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        self.fps = float(rate) if rate else 0.0
        self._tb = float(stream.time_base)
        self._start = stream.start_time or 0
        if stream.frames > 0:  # MP4: the container's sample count
            self.reported_frames = int(stream.frames)
        else:  # WebM stores no count: derive it from the duration
            if stream.duration is not None:
                seconds = stream.duration * self._tb
            elif self._container.duration is not None:
                seconds = self._container.duration / av.time_base
            else:
                seconds = 0.0
            self.reported_frames = round(seconds * self.fps)
        self._frames = None  # the decode iterator, positioned after frame self._last
        self._last = -1  # index of the last frame decoded (-1: none yet, at the start)
        self._probe = None  # demux-only handle for keyframe lookups
        self._wanted: set[int] = set()  # targets of the current frames_at call: never skipped
        self._skipped_sent: set[int] = set()  # frames sent under NONREF since the last seek
        self.decoded = 0  # frames decoded so far (for benches and tests)
        self.seeks = 0

    def _open(self, count: bool):
        container, remote = _open(self.path, count)
        if remote is not None:
            self._inputs.append(remote)
        return container

    @property
    def failed(self) -> bool:
        """A remote read failed: what this reader decodes from now on is not the file's."""
        return any(r.failure is not None for r in self._inputs)

    def _raise_remote_failure(self, cause: BaseException) -> None:
        for r in self._inputs:
            if r.failure is not None:
                raise r.failure from cause

    def close(self) -> None:
        self._container.close()
        if self._probe is not None:
            self._probe.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- index <-> timestamp -------------------------------------------------------------------
    def _index(self, pts: int) -> int:
        return round((pts - self._start) * self._tb * self.fps)

    def _pts(self, index: float) -> int:
        return round(self._start + index / (self.fps * self._tb))

    # -- keyframes -------------------------------------------------------------------------------
    def _keyframe_at_or_before(self, index: int) -> int:
        """Index of the latest keyframe presented at or before frame `index`."""
        if self._probe is None:
            self._probe = self._open(count=False)
        stream = self._probe.streams.video[0]
        back = 0.0
        while True:
            ts = self._pts(index - back)
            # A demuxer may index keyframes by decode time, which runs ahead of presentation
            # with B-frames: a keyframe just after `index` can be returned; step back then.
            self._probe.seek(max(ts, self._start), stream=stream, backward=True, any_frame=False)
            key = None
            for packet in self._probe.demux(stream):
                if packet.pts is not None and packet.is_keyframe:
                    key = self._index(packet.pts)
                    break
            if key is not None and key <= index:
                return key
            if key is None or ts <= self._start:
                return 0
            back = max(2 * back, 4.0)

    def _seek_to_keyframe(self, key: int) -> None:
        self._container.seek(max(self._pts(key), self._start), stream=self._stream, backward=True,
                             any_frame=False)
        self._frames = self._decode()
        self._last = key - 1  # frames before the keyframe may still come out (open GOP): skipped
        self._skipped_sent.clear()
        self.seeks += 1

    def _decode(self):
        """Frames in presentation order, from demuxed packets; between targets, non-reference
        frames are skipped (see the module docstring)."""
        ctx = self._stream.codec_context
        for packet in self._container.demux(self._stream):
            if self._skip_nonref:  # only inside frames_at: decode_all decodes everything
                index = self._index(packet.pts) if packet.pts is not None else None
                skip = bool(self._wanted) and index is not None and index not in self._wanted
                ctx.skip_frame = "NONREF" if skip else "DEFAULT"
                if skip:
                    self._skipped_sent.add(index)
            yield from ctx.decode(packet)

    def _next_frame(self) -> av.VideoFrame | None:
        if self._frames is None:
            self._frames = self._decode()
        try:
            frame = next(self._frames)
        except StopIteration:
            return None
        except _AV_ERRORS as e:
            raise ClipError("decode_failed", f"{self.path}: {type(e).__name__}: {e}") from e
        self.decoded += 1
        return frame

    # -- reads -------------------------------------------------------------------------------------
    def frames_at(self, indices: Iterable[int]) -> dict[int, av.VideoFrame]:
        """Decoded (unconverted) frames at the given 0-based indices, any order."""
        out: dict[int, av.VideoFrame] = {}
        targets = sorted(set(indices))
        for index in targets:
            if index < 0 or (self.reported_frames > 0 and index >= self.reported_frames):
                raise ClipError(
                    "frame_out_of_range", f"{self.path}: frame {index} outside 0..{self.reported_frames - 1}"
                )
        self._wanted = set(targets)
        try:
            for index in targets:
                out[index] = self._read_one(index)
        except (ClipError, *_AV_ERRORS) as e:  # the decoder's view of bytes a failed remote read never gave
            self._raise_remote_failure(e)
            raise
        finally:
            self._wanted = set()
        return out

    def _read_one(self, index: int) -> av.VideoFrame:
        if index <= self._last or index in self._skipped_sent:  # behind the decoder: back to its keyframe
            self._seek_to_keyframe(self._keyframe_at_or_before(index))
        elif index > self._last + 1:
            key = self._keyframe_at_or_before(index)
            if key > self._last + 1:  # a keyframe lies between: skip the frames before it
                self._seek_to_keyframe(key)
        return self._decode_until(index)

    def _decode_until(self, index: int) -> av.VideoFrame:
        while True:
            frame = self._next_frame()
            if frame is None:
                raise ClipError("decode_failed", f"{self.path}: stream ended before frame {index}")
            if frame.pts is None:
                continue
            got = self._index(frame.pts)
            if got <= self._last:
                continue  # leading frames of an open GOP, presented before the seek point
            if got > index:
                raise ClipError("decode_failed", f"{self.path}: frame {index} is missing (decoded {got} next)")
            self._last = got
            self._skipped_sent.discard(got)
            if got == index:
                return frame

    def read_at(self, indices: Iterable[int]) -> dict[int, np.ndarray]:
        """BGR frames at the given 0-based indices (any order). Missing frames raise ClipError."""
        return {i: to_bgr(f) for i, f in self.frames_at(indices).items()}

    def decode_all(self) -> list[av.VideoFrame]:
        """Every frame from the start, in order, unconverted (convert the ones you keep with to_bgr)."""
        if self._last >= 0 or self._frames is not None:
            self._seek_to_keyframe(0)
        self._last = -1
        frames = []
        try:
            while (frame := self._next_frame()) is not None:
                frames.append(frame)
        except (ClipError, *_AV_ERRORS) as e:
            self._raise_remote_failure(e)
            raise
        self._raise_remote_failure(EOFError(f"{self.path}: ended after {len(frames)} frames"))  # not the file's end
        self._last = len(frames) - 1
        return frames

    def read_all(self) -> list[np.ndarray]:
        """Every frame from the start, in order, as BGR arrays."""
        return [to_bgr(f) for f in self.decode_all()]
