"""Write videos with PyAV (a core dependency): OpenCV's wheels encode neither H.264 nor VP9."""

from __future__ import annotations

import fractions
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np


def encode_video(path: str | os.PathLike, frames_rgb: Iterable[np.ndarray], fps: fractions.Fraction | float,
                 width: int, height: int, codec: str = "libx264", options: dict[str, str] | None = None) -> None:
    """Encode RGB uint8 frames of exactly `width` x `height` (even sizes for yuv420p)."""
    import av

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rate = fps if isinstance(fps, fractions.Fraction) else fractions.Fraction(fps).limit_denominator(1001)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=rate)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.options = dict(options or {})
        for rgb in frames_rgb:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
