"""Fixtures for the policy backbone: the shared tiny pipeline (tests/conftest.py) loaded at 64 px, and images."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import one_torch_thread as _one_torch_thread

one_torch_thread = pytest.fixture(autouse=True)(_one_torch_thread)


@pytest.fixture(scope="session")
def enc64(tiny_model):
    """The tiny pipeline as an SCREncoder at 64 px (shared: tests that move or change it load their own)."""
    from scr_ft.encoder import SCREncoder

    return SCREncoder.from_pretrained(tiny_model, device="cpu", resolution=64)


@pytest.fixture(scope="session")
def frames() -> np.ndarray:
    """Three cameras' frames for a batch of two: uint8 [2, 3, 48, 72, 3] (non-square, not 64 px)."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:48, 0:72] / 48.0
    base = np.stack([np.sin(4 * xx), np.cos(3 * yy), xx * yy], -1) * 0.5 + 0.5
    out = np.stack([[np.roll(base, 7 * (b + 2 * c), axis=1) for c in range(3)] for b in range(2)])
    return ((out + rng.normal(0, 0.05, out.shape)) * 255).clip(0, 255).astype(np.uint8)
