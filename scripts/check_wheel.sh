#!/usr/bin/env bash
# Build the wheel, install it into a clean venv and run `scr-ft demo` from a folder outside the
# checkout: proves the package carries every file it reads (configs, card template, demo recipe).
#   bash scripts/check_wheel.sh [WORK_DIR]
# SCR_FT_TORCH picks the torch build (default the CPU pin); SCR_FT_WHEEL_PROBE=1 adds the probe extra
# and runs both suites' quick probe on the demo's export (scripts/check_user_torch.sh uses both).
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$(pwd)
work=${1:-$(mktemp -d)}
mkdir -p "$work"
PYTHON=${PYTHON:-python3}
rm -rf "$work/dist" "$work/venv" "$work/run"
"$PYTHON" -m pip wheel -q --no-deps -w "$work/dist" "$repo"
"$PYTHON" -m venv "$work/venv"
"$work/venv/bin/python" -m pip install -q "${SCR_FT_TORCH:-torch==2.13.0}"
wheel=$(ls "$work"/dist/scr_ft-*.whl)
probe=${SCR_FT_WHEEL_PROBE:-0}
"$work/venv/bin/python" -m pip install -q "${wheel}[train,sample$([ "$probe" = 1 ] && echo ,probe)]"
"$work/venv/bin/python" -m pip install -q --no-deps open_clip_torch   # the tiny model's CLIP vocabulary; --no-deps keeps its torchvision (and torch swap) out
mkdir -p "$work/run"
cd "$work/run"
"$work/venv/bin/scr-ft" demo --out demo --steps 4 2> stderr.log || { cat stderr.log >&2; exit 1; }
test -s demo/export/README.md && test -s demo/export/unet/config.json
# the default output carries no third-party noise (`scr-ft --verbose` brings it back)
if grep -E "requires torchvision|should be kept in float32|Loading weights" stderr.log; then
  echo "third-party noise in the demo's stderr (above)" >&2; exit 1
fi
if [ "$probe" = 1 ]; then
  for suite in franka-kitchen metaworld; do
    "$work/venv/bin/scr-ft" probe demo/export --suite "$suite" --quick > "probe-$suite.log" 2>&1 \
      || { rc=$?; tail -20 "probe-$suite.log" >&2; echo "probe --suite $suite exited $rc" >&2; exit 1; }
    grep -q "results.json" "probe-$suite.log"
  done
fi
echo "wheel OK: $wheel installed in a clean venv ran scr-ft demo$([ "$probe" = 1 ] && echo " and both quick probes") in $work/run"
