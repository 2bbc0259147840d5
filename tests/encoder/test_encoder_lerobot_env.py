"""An export made here loads in the lerobot environment (torch 2.10, diffusers 0.35, transformers 4.x)
and gives the same features as here. Skipped without that environment (scripts/setup_lerobot_env.sh)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tests.lerobot_env import REPO, needs_lerobot_env, run_in_lerobot_env

CASES = {  # the two probe presets (timestep 0; 200: fixed noise) and a prompted one (the tokenizer's path)
    "franka_kitchen": {"preset": "franka_kitchen"},
    "metaworld": {"preset": "metaworld"},
    "prompted": {"preset": "referring_expressions", "prompt": "open the microwave door"},
}


@pytest.mark.slow  # three encoder loads in a subprocess of the other environment
@needs_lerobot_env
def test_export_gives_the_same_features_in_the_lerobot_env(tmp_path, exported, images):
    from scr_ft.encoder import SCREncoder

    np.save(tmp_path / "images.npy", images)
    (tmp_path / "cases.json").write_text(json.dumps(CASES))
    run_in_lerobot_env([REPO / "tests" / "lerobot_env" / "encode_with_lerobot.py", exported,
                        tmp_path / "images.npy", tmp_path])
    versions = json.loads((tmp_path / "versions.json").read_text())
    assert versions["transformers"].startswith("4.") and versions["diffusers"].startswith("0.35")
    for name, case in CASES.items():
        case = dict(case)
        enc = SCREncoder.from_pretrained(exported, preset=case.pop("preset"), device="cpu", **case)
        with torch.no_grad():
            here = enc(images).float().numpy()
        there = np.load(tmp_path / f"{name}.npy", allow_pickle=False)
        assert there.shape == here.shape == (len(images), *enc.output_shape), name
        assert np.abs(here).max() > 0, name  # a blank output would match trivially
        np.testing.assert_allclose(there, here, rtol=1e-4, atol=1e-5 * np.abs(here).max(), err_msg=name)
