"""JPEG decode / resize / encode with OpenCV. Arrays are HxWx3 uint8 in OpenCV's BGR order."""

from __future__ import annotations

import cv2
import numpy as np

from ..errors import ClipError

_EOI = b"\xff\xd9"


def decode_image(data: bytes, what: str) -> np.ndarray:
    """Decode image bytes; a corrupt or truncated file raises ClipError('corrupt_image')."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ClipError("corrupt_image", f"{what}: not a decodable image")
    # OpenCV 4.x decodes a truncated JPEG into a grey-padded image with only a warning (5.x refuses it):
    # check the end marker so both behave alike.
    if data[:2] == b"\xff\xd8" and _EOI not in data[-1024:]:
        raise ClipError("corrupt_image", f"{what}: truncated JPEG (no end-of-image marker)")
    return img


def read_image_file(path: str) -> np.ndarray:
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise ClipError("missing_media", f"{path}: {e.strerror}") from e
    return decode_image(data, path)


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
