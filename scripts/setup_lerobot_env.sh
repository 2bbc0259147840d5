#!/usr/bin/env bash
# A second virtual environment, .venv-lerobot, with lerobot and this checkout of scr-ft:
#   bash scripts/setup_lerobot_env.sh [--optional]
# lerobot 0.4.x (format v3.0; the newest that installs on Python 3.11) pins torch<2.11, av<16,
# diffusers<0.36 and huggingface-hub<0.36, so it cannot share .venv with the trainer. The LeRobot
# source test (tests/sources/test_lerobot_source.py) runs its lerobot half with this env's python.
# Cost, measured on a 2-core x86_64 machine installing from PyPI: 8.4 GB on disk (pip resolves the
# CUDA build of torch 2.10 and its nvidia-* wheels; PyPI's torchvision 0.25-0.28 does not import
# beside a CPU torch, so the env cannot be slimmed that way), about 12 GB at the peak of the install,
# 4.5 min with a cold pip cache, 3.7 min warm.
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

if [ -x "$ENV/bin/python" ] && "$ENV/bin/python" -c "import lerobot, scr_ft.sources.lerobot" 2>/dev/null; then
  "$ENV/bin/python" -m pip install -q --no-deps -e .   # refresh this checkout's install
  echo "lerobot env already in $ENV"; exit 0
fi
free_gb=$("$PYTHON" -c "import shutil; print(shutil.disk_usage('.').free // 2**30)")
if [ "$free_gb" -lt "$need_gb" ]; then
  msg="setup_lerobot_env: ${free_gb} GB free here, the lerobot env needs about ${need_gb} GB while it installs"
  if [ "$optional" = 1 ]; then
    echo "$msg: skipped; tests/sources/test_lerobot_source.py's lerobot half will skip" >&2; exit 0
  fi
  echo "$msg (LEROBOT_MIN_FREE_GB overrides the check)" >&2; exit 1
fi

install() {  # one && chain: `set -e` does not apply inside a function called by `if !`
  { [ -x "$ENV/bin/python" ] || "$PYTHON" -m venv "$ENV"; } &&
  "$ENV/bin/python" -m pip install -q --upgrade pip &&
  # --no-cache-dir: a cached copy of the ~3.5 GB of CUDA wheels would double their footprint
  "$ENV/bin/python" -m pip install -q --no-cache-dir "${LEROBOT_SPEC:-lerobot==0.4.4}" &&
  # scr-ft itself, from this checkout, without its own dependency resolution (its train extra would
  # fight lerobot's pins); the data stage needs only these (imagehash: the rows' perceptual hash).
  "$ENV/bin/python" -m pip install -q --no-cache-dir numpy pyarrow pyyaml tqdm opencv-python-headless imagehash &&
  "$ENV/bin/python" -m pip install -q --no-deps -e . &&
  "$ENV/bin/python" -c "import lerobot, scr_ft.sources.lerobot; print('lerobot', lerobot.__version__, 'ready in $ENV')"
}
if ! install; then
  rm -rf "$ENV"   # a half-made env would make the test fail instead of skip
  if [ "$optional" = 1 ]; then
    echo "setup_lerobot_env: the install failed (above); $ENV removed, the lerobot test will skip" >&2; exit 0
  fi
  exit 1
fi
