# The demo recipe with every quality filter on, thresholds set for the sample clips
# (their EPIC frames score 550-1270 on the Laplacian, SS-v2 and Bridge 150-450):
#   scr-ft make-sample-data
#   scr-ft build-dataset data_recipes/demo_filters.yaml     # -> manifests/demo_filters
#   scr-ft inspect manifests/demo_filters --rejected        # counts per filter + rejected.png
# On real footage start near blur 60-100 and tune by looking at rejected.png.
name: demo_filters
seed: 0
frames_per_clip: 4
window: middle_third
image_size: 256
clips_per_shard: 4
filters:
  blur: {min_laplacian_var: 300}        # variance of the Laplacian of the grey 256 px frame
  exposure: {min_mean: 12, max_mean: 243}
  near_duplicates: {phash_hamming: 6, scope: dataset}   # marked in duplicate_of after the build
  caption: {min_words: 2}               # words of the clip's text, without the embodiment prefix
sources:
  - kind: epic_kitchens_100
    annotations: ${SCR_FT_SAMPLE_DATA:-../sample_data}/EPIC_100_train.csv
    media: ${SCR_FT_SAMPLE_DATA:-../sample_data}/EPIC-KITCHENS
  - kind: ssv2
    annotations: ${SCR_FT_SAMPLE_DATA:-../sample_data}/labels/train.json
    media: ${SCR_FT_SAMPLE_DATA:-../sample_data}/20bn-something-something-v2
  - kind: bridge_v2
    media: ${SCR_FT_SAMPLE_DATA:-../sample_data}/bridge/raw
