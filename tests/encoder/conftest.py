"""Fixtures for encoder tests: an encoder on the shared tiny pipeline (tests/conftest.py) and images."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="session")
def enc(tiny_model):
    from scr_ft.encoder import SCREncoder

    return SCREncoder.from_pretrained(tiny_model, device="cpu")


@pytest.fixture(scope="session")
def images() -> np.ndarray:
    """Two distinct smooth RGB frames, 96 x 128 (non-square: exercises resize + centre crop)."""
    yy, xx = np.mgrid[0:96, 0:128] / 96.0
    a = np.stack([np.sin(4 * xx), np.cos(3 * yy), xx * yy], -1)
    b = np.stack([np.cos(5 * yy), xx, np.sin(2 * (xx + yy))], -1)
    return ((np.stack([a, b]) * 0.5 + 0.5) * 255).clip(0, 255).astype(np.uint8)
