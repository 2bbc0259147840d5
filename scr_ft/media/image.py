"""JPEG decode / resize / encode with OpenCV. Arrays are HxWx3 uint8 in OpenCV's BGR order."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import cv2
import numpy as np

from .. import fs
from ..errors import ClipError

_EOI = b"\xff\xd9"

# `max_image_pixels` default. 8K video frames are 33 MP and full-frame camera stills about 60 MP, so
# real media passes; a decoded 100 MP frame is 300 MB of BGR, which one worker per core can hold,
# while a few hundred bytes of JPEG can claim 20000 x 20000 (1.2 GB and ~40 s to decode).
DEFAULT_MAX_IMAGE_PIXELS = 100_000_000

_max_pixels = DEFAULT_MAX_IMAGE_PIXELS  # until run_shard sets the recipe's


@contextlib.contextmanager
def max_image_pixels(limit: int) -> Iterator[None]:
    """The pixel limit of every decode in this process (`decode_image`, `VideoReader`) while inside.

    A process builds one recipe at a time: `run_shard` applies the recipe's limit while it reads a
    shard's clips, as it sets a source's `output_size`, so no decode call has to carry it.
    """
    global _max_pixels
    previous, _max_pixels = _max_pixels, int(limit)
    try:
        yield
    finally:
        _max_pixels = previous


def check_pixels(width: int, height: int, what: str) -> None:
    """Raises ClipError('image_too_large') when `width` x `height`, read from a header, exceeds the
    limit: checked before decoding, since the decode is what costs the memory."""
    if width * height > _max_pixels:
        raise ClipError("image_too_large", f"{what}: {width}x{height} pixels is above max_image_pixels "
                                           f"({_max_pixels:_}); raise it in the recipe if the media is real")


# JPEG start-of-frame markers (they hold the frame size): C0-CF except DHT (C4), JPG (C8), DAC (CC)
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG, PNG or WebP header without decoding; None for another format or
    a header too damaged to say."""
    if data[:2] == b"\xff\xd8":
        return _jpeg_size(data)
    if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR" and len(data) >= 24:
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return _webp_size(data)
    return None


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:  # stray bytes between segments: libjpeg skips to the next marker, so do we
            i = data.find(b"\xff", i)
            if i < 0:
                return None
            continue
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte before a marker
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # TEM, RSTn: no length field
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image, or start of scan before any frame header
            return None
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if marker in _SOF:
            if i + 9 > n:
                return None
            height, width = int.from_bytes(data[i + 5 : i + 7], "big"), int.from_bytes(data[i + 7 : i + 9], "big")
            return width, height
        if length < 2:
            return None
        i += 2 + length
    return None


def _webp_size(data: bytes) -> tuple[int, int] | None:
    chunk, body = data[12:16], data[20:]
    if chunk == b"VP8X" and len(body) >= 10:  # extended: 24-bit canvas width-1, height-1
        return int.from_bytes(body[4:7], "little") + 1, int.from_bytes(body[7:10], "little") + 1
    if chunk == b"VP8L" and len(body) >= 5 and body[0] == 0x2F:  # lossless: 14-bit width-1, height-1
        bits = int.from_bytes(body[1:5], "little")
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8 " and len(body) >= 10 and body[3:6] == b"\x9d\x01\x2a":  # lossy key frame
        return int.from_bytes(body[6:8], "little") & 0x3FFF, int.from_bytes(body[8:10], "little") & 0x3FFF
    return None


def check_header(what: str, head: bytes) -> None:
    """The pixel limit applied to the first bytes of an image file (see fs.read_bytes' `check`),
    so a huge one is refused before its body is fetched; a header not readable there is left to
    decode_image, which sees the whole file."""
    if size := image_size(head):
        check_pixels(*size, what)


def decode_image(data: bytes, what: str) -> np.ndarray:
    """Decode image bytes; a corrupt or truncated file raises ClipError('corrupt_image'), one whose
    header claims more pixels than the limit ClipError('image_too_large') before any decoding."""
    size = image_size(data)
    if size is None:  # a format whose size we cannot read first could be a bomb: not decoded
        raise ClipError("corrupt_image", f"{what}: not a JPEG, PNG or WebP image (or its header is damaged)")
    check_pixels(*size, what)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ClipError("corrupt_image", f"{what}: not a decodable image")
    # OpenCV 4.x decodes a truncated JPEG into a grey-padded image with only a warning (5.x refuses it):
    # check the end marker so both behave alike.
    if data[:2] == b"\xff\xd8" and _EOI not in data[-1024:]:
        raise ClipError("corrupt_image", f"{what}: truncated JPEG (no end-of-image marker)")
    return img


def read_image_file(path: str) -> np.ndarray:
    return next(read_image_files([path]))


def read_image_files(paths: list[str]) -> Iterator[np.ndarray]:
    """Each image decoded, in order; remote files are fetched together (fs.read_many), each header
    checked against the pixel limit before its body is fetched."""
    data = fs.read_many(paths, check=check_header)
    for path in paths:
        try:
            raw = next(data)
        except OSError as e:
            raise ClipError("missing_media", f"{path}: {e.strerror or e}") from e
        yield decode_image(raw, path)


def resize_center_crop(img: np.ndarray, size: int) -> np.ndarray:
    """The centre square, resized to `size` (area filter when shrinking).

    Cropping first resizes only the pixels kept: 1.7x cheaper than resizing a 16:9 frame whole.
    """
    h, w = img.shape[:2]
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    img = img[top : top + side, left : left + side]
    if side != size:
        interp = cv2.INTER_AREA if side > size else cv2.INTER_CUBIC
        return cv2.resize(img, (size, size), interpolation=interp)
    return np.ascontiguousarray(img)


def encode_jpeg(img: np.ndarray, quality: int = 95) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()
