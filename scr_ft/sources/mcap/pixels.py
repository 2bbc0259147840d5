"""Decoded image messages -> BGR uint8 pixels: compressed (JPEG, PNG, WebP) and raw (rgb8 ... mono16)."""

from __future__ import annotations

import base64
from typing import Any

import numpy as np

from ...errors import ClipError
from ...media import decode_image
from ...media.image import check_pixels

_COMPRESSED_FORMATS = ("jpeg", "jpg", "png", "webp")
_MAGIC = ((b"\xff\xd8", "jpeg"), (b"\x89PNG", "png"), (b"RIFF", "webp"))


def msg_field(msg: Any, name: str, default: Any = None) -> Any:
    return msg.get(name, default) if isinstance(msg, dict) else getattr(msg, name, default)


def payload(msg: Any) -> bytes:
    data = msg_field(msg, "data", b"")
    if isinstance(data, str):  # JSON encodes bytes as base64
        return base64.b64decode(data)
    return bytes(data)


def message_image(kind: str, msg: Any, where: str) -> np.ndarray:
    """BGR uint8 image of a decoded CompressedImage / Image / RawImage message."""
    data = payload(msg)
    if kind == "compressed":
        fmt = str(msg_field(msg, "format", "") or "").lower()
        if not fmt:  # some recorders leave it empty: the bytes say what they are
            fmt = next((name for magic, name in _MAGIC if data.startswith(magic)), "")
        if "compresseddepth" in fmt or not any(f in fmt for f in _COMPRESSED_FORMATS):
            raise ClipError("unsupported_encoding", f"{where}: compressed image format {fmt or '<empty>'!r} "
                                                    f"(supported: {', '.join(_COMPRESSED_FORMATS)})")
        return decode_image(data, where)
    height, width = int(msg_field(msg, "height", 0)), int(msg_field(msg, "width", 0))
    encoding = str(msg_field(msg, "encoding", "")).lower()
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "mono16": 2}.get(encoding)
    if channels is None:
        raise ClipError("unsupported_encoding", f"{where}: raw image encoding {encoding!r} "
                                                "(supported: rgb8, bgr8, rgba8, bgra8, mono8, mono16)")
    check_pixels(width, height, where)
    row = width * channels
    step = int(msg_field(msg, "step", 0) or row)
    if height <= 0 or width <= 0 or step < row or len(data) < step * (height - 1) + row:
        raise ClipError("corrupt_image", f"{where}: {len(data)} bytes for {width}x{height} {encoding}, step {step}")
    rows = np.frombuffer(data, np.uint8, count=step * (height - 1) + row)
    rows = np.lib.stride_tricks.as_strided(rows, (height, row), (step, 1))
    if encoding == "mono16":
        big = bool(msg_field(msg, "is_bigendian", False))
        pixels = rows.copy().view(">u2" if big else "<u2").reshape(height, width)
        gray = (pixels >> 8).astype(np.uint8)
        return np.repeat(gray[..., None], 3, axis=2)
    img = rows.reshape(height, width, channels) if channels > 1 else rows.reshape(height, width, 1)
    if encoding == "rgb8":
        return np.ascontiguousarray(img[..., ::-1])
    if encoding in ("bgra8", "rgba8"):
        img = img[..., :3]
        return np.ascontiguousarray(img[..., ::-1] if encoding == "rgba8" else img)
    if encoding == "mono8":
        return np.repeat(img, 3, axis=2)
    return np.ascontiguousarray(img)

