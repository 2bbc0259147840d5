# The paper's SCR-FT fine-tuning mix (~1.3 M image-text pairs).
#   export EPIC_KITCHENS_ROOT=/data/epic SSV2_ROOT=/data/ssv2 BRIDGE_ROOT=/data/bridge
#   scr-ft build-dataset data_recipes/scr_ft_mix.yaml --out manifests/scr_ft_mix --workers 16
#
# How the per-source counts are chosen: the paper gives only the total (1.3 M pairs, four frames
# from the middle third of each clip) and says it uses "subsets" of the three datasets. This
# recipe takes every annotated clip of the public train + validation splits:
#   EPIC-KITCHENS-100   67,217 + 9,668   =  76,885 narrations
#   Something-Something-v2  168,913 + 24,777 = 193,690 videos
#   BridgeData V2 raw   ~50,365 teleoperated trajectories with language (scripted ones have none
#                       and are skipped as no_language)
#   = 320,940 clips x 4 frames = 1,283,760 pairs, the paper's ~1.3 M. Cap a source with
#   max_clips (a seeded subset) to change the balance.
name: scr_ft_mix
seed: 0
frames_per_clip: 4        # paper: four random frames ...
window: middle_third      # ... from the middle third of each clip
image_size: 256           # the fine-tuning resolution (latents 32x32x4)
clips_per_shard: 256      # ~1000 rows, ~20 MB per shard
clip_timeout_s: 300       # a clip that hangs a decoder this long is recorded as failed
sources:
  - kind: epic_kitchens_100
    annotations:          # from the epic-kitchens-100-annotations repository
      - ${EPIC_KITCHENS_ROOT}/annotations/EPIC_100_train.csv
      - ${EPIC_KITCHENS_ROOT}/annotations/EPIC_100_validation.csv
    media: ${EPIC_KITCHENS_ROOT}/EPIC-KITCHENS   # P01/videos/P01_01.MP4 or P01/rgb_frames/P01_01.tar
    frames_from: auto     # the MP4 when present (seeked by time), else the frame tar / folder
    embodiment: Human hand
  - kind: ssv2
    annotations:
      - ${SSV2_ROOT}/labels/train.json
      - ${SSV2_ROOT}/labels/validation.json
    media: ${SSV2_ROOT}/20bn-something-something-v2
    embodiment: Human hand
  - kind: bridge_v2
    media: ${BRIDGE_ROOT}/raw
    camera: images0       # the fixed over-the-shoulder view
    embodiment: Robot hand
