# BridgeData V2 raw release alone: ~50 k trajectories with language -> ~200 k pairs.
#   export BRIDGE_ROOT=/data/bridge
#   scr-ft build-dataset data_recipes/bridge_v2.yaml --workers 16
# Trajectories without lang.txt (mostly scripted) are skipped and counted as no_language.
# The .pkl files beside the images are never opened.
name: bridge_v2
seed: 0
sources:
  - kind: bridge_v2
    media: ${BRIDGE_ROOT}/raw
    camera: images0        # images0..images3: the views; images0 is the fixed one
    embodiment: Robot hand
