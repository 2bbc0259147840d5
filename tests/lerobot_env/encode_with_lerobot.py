"""Run inside the lerobot environment by tests/encoder/test_encoder_lerobot_env.py.

    python tests/lerobot_env/encode_with_lerobot.py MODEL IMAGES.npy OUT

Loads MODEL (an scr-ft export made in the main environment) with `SCREncoder.from_pretrained` for
each case of OUT/cases.json ({name: {"preset": ..., overrides...}}), encodes IMAGES.npy (uint8
[N, H, W, 3]) and writes OUT/<name>.npy (float32 features) and OUT/versions.json.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import diffusers
import numpy as np
import torch
import transformers

from scr_ft.encoder import SCREncoder


def main() -> None:
    model, images, out = sys.argv[1], np.load(sys.argv[2], allow_pickle=False), Path(sys.argv[3])
    for name, case in json.loads((out / "cases.json").read_text()).items():
        case = dict(case)
        enc = SCREncoder.from_pretrained(model, preset=case.pop("preset"), device="cpu", **case)
        with torch.no_grad():
            np.save(out / f"{name}.npy", enc(images).float().numpy())
    (out / "versions.json").write_text(json.dumps({"torch": torch.__version__, "diffusers": diffusers.__version__,
                                                   "transformers": transformers.__version__}))


if __name__ == "__main__":
    main()
