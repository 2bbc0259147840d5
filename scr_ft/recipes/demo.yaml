# The embedded default: the sample clips scr-ft generates itself, in the three real layouts.
#   scr-ft make-sample-data                      # writes ./sample_data
#   scr-ft build-dataset data_recipes/demo.yaml  # -> manifests/demo
# (`scr-ft demo` does both and points SCR_FT_SAMPLE_DATA at its own copy.)
# Paths are relative to this file; ${VAR:-default} reads the environment.
name: demo
seed: 0
frames_per_clip: 4        # paper: four random frames ...
window: middle_third      # ... from the middle third of each clip
image_size: 256
clips_per_shard: 4        # tiny shards so the demo exercises several
sources:
  - kind: epic_kitchens_100
    annotations: ${SCR_FT_SAMPLE_DATA:-../sample_data}/EPIC_100_train.csv
    media: ${SCR_FT_SAMPLE_DATA:-../sample_data}/EPIC-KITCHENS
    embodiment: Human hand
  - kind: ssv2
    annotations: ${SCR_FT_SAMPLE_DATA:-../sample_data}/labels/train.json
    media: ${SCR_FT_SAMPLE_DATA:-../sample_data}/20bn-something-something-v2
    embodiment: Human hand
  - kind: bridge_v2
    media: ${SCR_FT_SAMPLE_DATA:-../sample_data}/bridge/raw
    embodiment: Robot hand
