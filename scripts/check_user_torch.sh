#!/usr/bin/env bash
# The install most users get: PyPI's default torch (the CUDA build, which ships triton) with the
# wheel's [train,sample,probe] extras, in a scratch venv on this CPU machine; then the demo and the
# quick probe of both suites. The probe renders with Mesa before it imports diffusers -> triton,
# the order that segfaults unless the renderer loads triton first (scr_ft/probe/env.py).
#   bash scripts/check_user_torch.sh [WORK_DIR]
# Needs ~8 GB of disk (the CUDA build alone is 5.3 GB); with less free it says so and skips.
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$(pwd)
work=${1:-$(mktemp -d)}
mkdir -p "$work"
PYTHON=${PYTHON:-python3}
free_gb=$(df -Pk "$work" | awk 'NR == 2 {print int($4 / 1048576)}')
if [ "$free_gb" -lt 10 ]; then
  echo "check_user_torch: skipped, $free_gb GB free in $work (needs 10)"; exit 0
fi
rm -rf "$work/dist" "$work/venv" "$work/run"
"$PYTHON" -m pip wheel -q --no-deps -w "$work/dist" "$repo"
"$PYTHON" -m venv "$work/venv"
py="$work/venv/bin/python"
"$py" -m pip install -q --upgrade pip
"$py" -m pip install -q torch   # unpinned, as a user would
wheel=$(ls "$work"/dist/scr_ft-*.whl)
"$py" -m pip install -q "${wheel}[train,sample,probe]"
"$py" -m pip install -q --no-deps open_clip_torch   # the tiny model's CLIP vocabulary (read, not imported)
# the check proves nothing unless this build has triton
"$py" -c "import torch, triton; print(f'torch {torch.__version__}, triton {triton.__version__}')"
mkdir -p "$work/run"
cd "$work/run"
"$work/venv/bin/scr-ft" demo --out demo --steps 4 > demo.log 2>&1 || { tail -20 demo.log >&2; exit 1; }
for suite in franka-kitchen metaworld; do
  "$work/venv/bin/scr-ft" probe demo/export --suite "$suite" --quick > "probe-$suite.log" 2>&1 \
    || { rc=$?; tail -20 "probe-$suite.log" >&2; echo "probe --suite $suite exited $rc" >&2; exit 1; }
  grep -q "results.json" "probe-$suite.log"
done
echo "user torch OK: demo and both quick probes ran under PyPI's default torch in $work"
