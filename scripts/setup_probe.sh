#!/usr/bin/env bash
# The probe's extra on top of scripts/setup.sh: Mesa's EGL/OSMesa (offscreen MuJoCo rendering without
# a GPU or display) and both suites' simulators into the main .venv.
#   bash scripts/setup_probe.sh            # then: MUJOCO_GL=egl (default) or osmesa
# mujoco: FrankaKitchen-v1 fails on 3.12+ (gymnasium-robotics' joint lookup) and runs on 3.3.0;
# metaworld 3.1.1 pins mujoco==3.3.0, so both suites share mujoco 3.3.0.
# torch is pinned on the command line so pip can never swap the installed build.
set -euo pipefail
cd "$(dirname "$0")/.."
PKGS="libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 libosmesa6-dev"
if command -v apt-get >/dev/null; then
  missing=$(for p in $PKGS; do dpkg -s "$p" >/dev/null 2>&1 || echo "$p"; done)
  if [ -n "$missing" ]; then
    SUDO=$([ "$(id -u)" = 0 ] && echo "" || echo sudo)
    $SUDO apt-get update -q && $SUDO apt-get install -y -q --no-install-recommends $missing
  fi
else
  echo "no apt-get: install Mesa EGL (libEGL + llvmpipe) or OSMesa with your package manager" >&2
fi
[ -x .venv/bin/python ] || bash scripts/setup.sh
TORCH=$(.venv/bin/python -c "import torch; print(torch.__version__)")
.venv/bin/python -m pip install -q "gymnasium>=1.1" gymnasium-robotics "metaworld==3.1.1" "mujoco>=3.3.0,<3.12" \
  "torch==${TORCH}" -c scripts/constraints.txt  # the versions bench/gpu_check.sh carries
MUJOCO_GL=egl .venv/bin/python -c "from scr_ft.probe.envs.kitchen import KitchenEnv; e = KitchenEnv('light_on', ('left',), 64); \
e.reset(0); assert e.render('left').std() > 0; e.close(); \
from scr_ft.probe.envs.metaworld import MetaWorldEnv; m = MetaWorldEnv('drawer-open', ('top_cap2',), 64); \
m.reset(0); assert m.render('top_cap2').std() > 0; m.close(); \
print('probe extra ready: Franka-Kitchen and Meta-World render offscreen (EGL)')"
