"""bench/probe_diagnostics.py reads features as BC's head receives them, and z-scored."""

from __future__ import annotations

import numpy as np
import torch

from tests.conftest import load_script


def _bench():
    return load_script("bench/probe_diagnostics.py")


def test_shift_readout_sees_a_scale_problem_only_without_z_scoring():
    # the shift lives in one feature 1e-4 as large as 200 noise features: z-scoring finds it at
    # any ridge strength tried, the raw readout (what an unnormalised head gets) cannot
    rng = np.random.default_rng(0)
    n, n_fit = 300, 200
    shift = rng.normal(size=(n, 2))
    noise = rng.normal(size=(n, 200)) * 10.0
    feats = torch.from_numpy(np.concatenate([shift * 1e-3, noise], 1))
    bench = _bench()
    raw = bench.shift_r2(feats, shift, n_fit, standardise=False)
    z = bench.shift_r2(feats, shift, n_fit, standardise=True)
    assert z > 0.5 and raw < 0.1, (raw, z)
    # the same information at a usable scale: both readouts find it
    feats[:, :2] *= 1e4
    assert bench.shift_r2(feats, shift, n_fit, standardise=False) > 0.5
