#!/usr/bin/env bash
# A second virtual environment, .venv-lerobot, with lerobot and this checkout of scr-ft:
#   bash scripts/setup_lerobot_env.sh
# lerobot 0.4.x (format v3.0; the newest that installs on Python 3.11) pins torch<2.11, av<16,
# diffusers<0.36 and huggingface-hub<0.36, so it cannot share .venv with the trainer. The LeRobot
# source test (tests/test_lerobot_source.py) runs its lerobot half with this env's python.
# Cost, measured on a 2-core x86_64 machine installing from PyPI: 8.3 GB on disk (pip resolves the
# CUDA build of torch 2.10 and its nvidia-* wheels), 4.5 min with a cold pip cache, 3.7 min warm.
# LEROBOT_SPEC overrides the pin (e.g. "lerobot==0.4.3"), LEROBOT_ENV the folder, PYTHON the interpreter.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
ENV=${LEROBOT_ENV:-.venv-lerobot}  # where the environment goes
[ -x "$ENV/bin/python" ] || "$PYTHON" -m venv "$ENV"
"$ENV/bin/python" -m pip install -q --upgrade pip
"$ENV/bin/python" -m pip install -q "${LEROBOT_SPEC:-lerobot==0.4.4}"
# scr-ft itself, from this checkout, without its own dependency resolution (its train extra would
# fight lerobot's pins); the data stage needs only these (imagehash: the rows' perceptual hash).
"$ENV/bin/python" -m pip install -q numpy pyarrow pyyaml tqdm opencv-python-headless imagehash
"$ENV/bin/python" -m pip install -q --no-deps -e .
"$ENV/bin/python" -c "import lerobot, scr_ft.sources.lerobot; print('lerobot', lerobot.__version__, 'ready in $ENV')"
