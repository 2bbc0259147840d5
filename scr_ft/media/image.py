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
    """Resize so the short side is `size` (area filter when shrinking), then crop the centre square."""
    h, w = img.shape[:2]
    scale = size / min(h, w)
    if scale != 1.0:
        new_w, new_h = max(size, round(w * scale)), max(size, round(h * scale))
        interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC
        img = cv2.resize(img, (new_w, new_h), interpolation=interp)
        h, w = new_h, new_w
    top, left = (h - size) // 2, (w - size) // 2
    return np.ascontiguousarray(img[top : top + size, left : left + size])


def encode_jpeg(img: np.ndarray, quality: int = 95) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()
