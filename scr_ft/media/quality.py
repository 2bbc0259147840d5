"""Per-frame quality measures stored in every manifest row: sharpness, exposure, perceptual hash.

All three are taken on the stored `image_size` frame (after resize and crop, before JPEG), so a
threshold means the same thing for every source and can be re-applied later from the columns.

The perceptual hash is imagehash's `phash` (DCT of the 32x32 grey image, low 8x8 block against
its median: 64 bits). scr-ft keeps a library for it instead of its own code: the hash must be
the one other tools compute (`imagehash.hex_to_hash(f"{phash:016x}")` gives it back), and the
installed OpenCV wheel (opencv-python-headless) has no contrib `img_hash` module; the contrib
wheel would replace the `cv2` package that every other stage imports.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True, slots=True)
class FrameQuality:
    laplacian_var: float  # variance of the Laplacian of the grey frame (low: blurred or flat)
    mean_luma: float  # mean grey level, 0-255 (low: dark, high: blown out)
    phash: int  # 64-bit perceptual hash, as an unsigned integer


def _require_imagehash():
    try:
        import imagehash
        from PIL import Image
    except ImportError as e:  # a core dependency; only a broken install gets here
        raise ImportError("scr-ft's perceptual hash needs imagehash: pip install imagehash") from e
    return imagehash, Image


def perceptual_hash(grey: np.ndarray) -> int:
    """imagehash.phash of a grey uint8 image, as a 64-bit unsigned integer (its hex string's value)."""
    imagehash, Image = _require_imagehash()
    return int(str(imagehash.phash(Image.fromarray(grey))), 16)


def frame_quality(image_bgr: np.ndarray) -> FrameQuality:
    grey = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
    return FrameQuality(
        laplacian_var=float(cv2.Laplacian(grey, cv2.CV_64F).var()),
        mean_luma=float(grey.mean()),
        phash=perceptual_hash(grey),
    )


def hamming(a: int, b: int) -> int:
    return (a ^ b).bit_count()
