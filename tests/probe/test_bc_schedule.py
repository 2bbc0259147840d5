"""BC's learning-rate schedule: `cosine` changes the training (same seed and batches as `constant`,
the paper's), an unknown schedule is refused, and the small protocol evaluates the final policy only."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scr_ft.probe import ProbeConfig
from scr_ft.probe.bc import train_bc_many
from scr_ft.probe.features import TaskFeatures


def _data():
    rng = np.random.default_rng(0)
    return TaskFeatures(torch.from_numpy(rng.normal(size=(40, 3)).astype(np.float32)),
                        rng.normal(size=(40, 24)).astype(np.float32), rng.normal(size=(40, 9)).astype(np.float32), [40])


def test_cosine_schedule_is_applied_and_unknown_ones_are_refused():
    data = _data()
    cos, const = (train_bc_many([(data, 0)], 3, 16, 1e-2, 16, 0, lr_schedule=s)[0] for s in ("cosine", "constant"))
    # same seed, same batches: only the rates of epochs 2 and 3 differ
    assert cos.history[-1]["epoch"] == const.history[-1]["epoch"] == 3
    assert cos.history[-1]["loss"] != const.history[-1]["loss"]
    with pytest.raises(ValueError, match="lr_schedule 'linear' unknown"):
        train_bc_many([(data, 0)], 1, 16, 1e-2, 16, 0, lr_schedule="linear")
    with pytest.raises(ValueError, match="lr_schedule"):
        ProbeConfig(lr_schedule="linear").validate()
    assert ProbeConfig.protocol("small").eval_every == ProbeConfig.protocol("small").epochs  # the final policy only
