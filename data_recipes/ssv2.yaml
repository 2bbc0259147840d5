# Something-Something-v2 alone (train split): 168,913 videos -> ~676 k pairs.
#   export SSV2_ROOT=/data/ssv2
#   scr-ft build-dataset data_recipes/ssv2.yaml --workers 16
# Each WebM is a whole clip; a truncated file (fewer decoded frames than its duration) fails.
name: ssv2
seed: 0
sources:
  - kind: ssv2
    annotations: ${SSV2_ROOT}/labels/train.json   # older copies: something-something-v2-train.json
    media: ${SSV2_ROOT}/20bn-something-something-v2
    embodiment: Human hand
