# EPIC-KITCHENS-100 alone (train split): 67,217 narrations -> ~269 k pairs.
#   export EPIC_KITCHENS_ROOT=/data/epic
#   scr-ft build-dataset data_recipes/epic_kitchens_100.yaml --workers 16
# Frame numbers are 1-based on a 60 fps grid (50 fps for P01_101-style extension videos); MP4s
# are read by time, so a 59.94 fps video does not drift a frame every 17 s.
name: epic_kitchens_100
seed: 0
sources:
  - kind: epic_kitchens_100
    annotations: ${EPIC_KITCHENS_ROOT}/annotations/EPIC_100_train.csv
    media: ${EPIC_KITCHENS_ROOT}/EPIC-KITCHENS
    frames_from: auto      # auto | video | rgb_frames
    # participants: [P01, P02]   # optional filter
    embodiment: Human hand
