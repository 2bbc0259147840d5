# BridgeData V2 as a local LeRobot dataset (a hub port downloaded beforehand; nothing is fetched):
#   export BRIDGE_LEROBOT_ROOT=/data/bridge_v2_lerobot    # the folder holding meta/info.json
#   .venv-lerobot/bin/scr-ft build-dataset data_recipes/bridge_v2_lerobot.yaml --workers 16
# Format v3.0 is read through lerobot (pip install 'scr-ft[lerobot]', or bash scripts/setup_lerobot_env.sh);
# v2.1 roots are read from their files, no lerobot needed (AV1 videos need opencv-python-headless 5.x then).
# One clip per episode and camera; caption = "Robot hand " + the episode's task.
name: bridge_v2_lerobot
seed: 0
sources:
  - kind: lerobot
    media: ${BRIDGE_LEROBOT_ROOT:-bridge_v2_lerobot}
    # Hub ports name their cameras differently: read meta/info.json (features with dtype video).
    # Omitted, the first observation.images.* feature is used; several give one clip each.
    cameras: [observation.images.image_0]
    embodiment: Robot hand
