#!/usr/bin/env bash
# One-command setup: a virtual environment in .venv with scr-ft and everything its tests need.
#   bash scripts/setup.sh
# torch is installed first and pinned (SCR_FT_TORCH overrides it, e.g. a CUDA build on a GPU
# machine): installing the package first would let pip pull a multi-GB default build.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q "${SCR_FT_TORCH:-torch==2.13.0}"
# the pin again: nothing in the extras (diffusers, accelerate, datasets, ...) may swap torch
.venv/bin/python -m pip install -q -e ".[dev,train]" "${SCR_FT_TORCH:-torch==2.13.0}"
# the tiny test pipeline reads the CLIP BPE vocabulary shipped in this wheel; --no-deps keeps its
# torchvision requirement (and the torch upgrade it would pull) out
.venv/bin/python -m pip install -q --no-deps open_clip_torch
echo "scr-ft installed in .venv: . .venv/bin/activate && scr-ft --help"
