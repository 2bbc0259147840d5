#!/usr/bin/env bash
# A second virtual environment, .venv-lerobot, with lerobot and this checkout of scr-ft:
#   bash scripts/setup_lerobot_env.sh [--optional]
# lerobot 0.4.x (format v3.0; the newest that installs on Python 3.11) pins torch<2.11, av<16,
# diffusers<0.36 and huggingface-hub<0.36, so it cannot share .venv with the trainer. Beside lerobot it
# holds what scr-ft's encoder and probe need there (transformers 4.x, mujoco 3.3.0, gymnasium-robotics,
# metaworld 3.1.1), pinned so that lerobot's own packages stay as lerobot installed them, and the
# `scr` policy plugin (plugins/lerobot_policy_scr) when this checkout has it. The tests that run its
# python (tests/sources/test_lerobot_source.py, tests/probe/test_demos_lerobot.py,
# tests/encoder/test_encoder_lerobot_env.py, the plugin's) skip without it.
# Cost, measured on a 2-core x86_64 machine installing from PyPI: 8.7 GB on disk (8.4 GB is lerobot:
# pip resolves the CUDA build of torch 2.10 and its nvidia-* wheels; PyPI's torchvision 0.25-0.28 does
# not import beside a CPU torch, so the env cannot be slimmed that way; scr-ft's parts add 0.3 GB),
# about 12 GB at the peak of the install; lerobot alone took 4.5 min with a cold pip cache, 3.7 min
# warm; the whole script 29 min at load average ~15 (other jobs on the 2 cores), of which scr-ft's
# parts 27 s at load ~4; the "already there" refresh 51 s at load ~14 (the 12 GB peak and the 4.5/3.7 min
# are an earlier measurement at low load).
# --optional (what .ci/run passes): with less than LEROBOT_MIN_FREE_GB free (default 14), or when
# the install fails, say why, leave no half-made env behind and exit 0; the test then skips.
# LEROBOT_SPEC overrides the pin (e.g. "lerobot==0.4.3"), LEROBOT_ENV the folder, PYTHON the interpreter.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
ENV=${LEROBOT_ENV:-.venv-lerobot}  # where the environment goes
optional=0
[ "${1:-}" = "--optional" ] && optional=1
need_gb=${LEROBOT_MIN_FREE_GB:-14}

PLUGIN=plugins/lerobot_policy_scr  # the `scr` policy type (LeRobot finds lerobot_policy_* distributions)
CHECK="import lerobot, scr_ft.sources.lerobot, transformers, gymnasium_robotics, metaworld, mujoco"

scr_ft_parts() {  # what scr-ft's encoder and probe need beside lerobot, then this checkout (and its plugin)
  local cons="$ENV/scr_ft_constraints.txt"  # kept in the env: what its lerobot half was pinned to
  # a constraint on every package lerobot installed, at its installed version: pip may add packages but
  # never swap lerobot's torch (< 2.11), diffusers (< 0.36) or huggingface-hub (< 0.36) for newer ones
  "$ENV/bin/python" -m pip freeze --exclude-editable | grep -v ' @ ' > "$cons" &&
  # transformers: the encoder's CLIP text tower (4.x: 5.x needs huggingface-hub >= 1.0); the probe's
  # simulators as scripts/setup_probe.sh pins them (mujoco 3.3.0: metaworld 3.1.1's pin, and FrankaKitchen
  # fails on 3.12+); the data stage's own needs (imagehash: the rows' perceptual hash)
  "$ENV/bin/python" -m pip install -q --no-cache-dir -c "$cons" "transformers>=4.38,<5" "mujoco==3.3.0" \
    gymnasium-robotics "metaworld==3.1.1" numpy pyarrow pyyaml tqdm opencv-python-headless imagehash &&
  # scr-ft from this checkout without its own dependency resolution (its train extra would fight lerobot's pins)
  "$ENV/bin/python" -m pip install -q --no-deps -e . &&
  { [ ! -d "$PLUGIN" ] || "$ENV/bin/python" -m pip install -q --no-deps -e "$PLUGIN"; } &&
  "$ENV/bin/python" -c "$CHECK"
}

if [ -x "$ENV/bin/python" ] && "$ENV/bin/python" -c "import lerobot" 2>/dev/null; then
  scr_ft_parts   # refresh: this checkout, its plugin, and any part added since the env was made
  echo "lerobot env already in $ENV (refreshed)"; exit 0
fi
free_gb=$("$PYTHON" -c "import shutil; print(shutil.disk_usage('.').free // 2**30)")
if [ "$free_gb" -lt "$need_gb" ]; then
  msg="setup_lerobot_env: ${free_gb} GB free here, the lerobot env needs about ${need_gb} GB while it installs"
  if [ "$optional" = 1 ]; then
    echo "$msg: skipped; the tests that need the lerobot env will skip" >&2; exit 0
  fi
  echo "$msg (LEROBOT_MIN_FREE_GB overrides the check)" >&2; exit 1
fi

install() {  # one && chain: `set -e` does not apply inside a function called by `if !`
  { [ -x "$ENV/bin/python" ] || "$PYTHON" -m venv "$ENV"; } &&
  "$ENV/bin/python" -m pip install -q --upgrade pip &&
  # --no-cache-dir: a cached copy of the ~3.5 GB of CUDA wheels would double their footprint
  "$ENV/bin/python" -m pip install -q --no-cache-dir "${LEROBOT_SPEC:-lerobot==0.4.4}" &&
  scr_ft_parts &&
  "$ENV/bin/python" -c "import lerobot, scr_ft.sources.lerobot; print('lerobot', lerobot.__version__, 'ready in $ENV')"
}
if ! install; then
  rm -rf "$ENV"   # a half-made env would make the test fail instead of skip
  if [ "$optional" = 1 ]; then
    echo "setup_lerobot_env: the install failed (above); $ENV removed, the lerobot test will skip" >&2; exit 0
  fi
  exit 1
fi
