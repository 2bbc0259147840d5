#!/usr/bin/env bash
# The prepared GPU check (bench/gpu_check.py): bare U-Net step, `scr-ft train`, the encoder.
#
#   bash bench/gpu_check.sh --download-wheels   # here, with pip's index: fetch the cp312 wheels into .whl/
#   bash bench/gpu_check.sh                     # on the GPU machine: install .whl/ into a temp folder, run
#   bash bench/gpu_check.sh --dry-run           # anywhere: every import and argument, tiny, on CPU
#
# The GPU machine runs Python 3.12 with torch, accelerate and transformers but without diffusers
# and PyAV, and has no package index: the wheels travel in the repo tree, in the git-ignored
# .whl/ folder (SCR_FT_WHEELS overrides it; "none" skips the install). Other arguments go to
# bench/gpu_check.py (see its --help). Sized to finish in ~8 min on an H100/H200.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
WHEELS=${SCR_FT_WHEELS:-.whl}
# what the GPU machine lacks; versions match scripts/setup.sh's environment
PACKAGES=(diffusers==0.43.0 av==18.1.1 open_clip_torch==4.3.0 importlib_metadata==10.2.0)

if [ "${1:-}" = "--download-wheels" ]; then
  mkdir -p "$WHEELS"
  "$PYTHON" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    -d "$WHEELS" "${PACKAGES[@]}"
  ls -l "$WHEELS"
  exit 0
fi

if [ "$WHEELS" != none ] && compgen -G "$WHEELS/*.whl" >/dev/null; then
  site=$(mktemp -d /tmp/scr_ft_site.XXXXXX)
  trap 'rm -rf "$site"' EXIT
  "$PYTHON" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$site" "$WHEELS"/*.whl
  export PYTHONPATH="$site${PYTHONPATH:+:$PYTHONPATH}"
  echo "installed $(ls "$WHEELS"/*.whl | wc -l) wheels from $WHEELS into $site"
else
  echo "no wheels in $WHEELS: using the installed packages"
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1 TOKENIZERS_PARALLELISM=false
"$PYTHON" bench/gpu_check.py "$@"
