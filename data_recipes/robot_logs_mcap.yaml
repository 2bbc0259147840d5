# Your own robot recordings (.mcap: ROS 2 bags or Foxglove), cut at each spoken/typed instruction:
#   export ROBOT_LOGS=/data/robot_logs                    # searched recursively for *.mcap
#   scr-ft build-dataset data_recipes/robot_logs_mcap.yaml --workers 8
# Needs pip install 'scr-ft[mcap]'. A segment runs from one /instruction message (std_msgs/msg/String)
# to the next different one; re-published identical instructions extend the same segment.
name: robot_logs_mcap
seed: 0
sources:
  - kind: mcap
    media: ${ROBOT_LOGS:-robot_logs}
    # sensor_msgs/msg/CompressedImage or Image (CDR), foxglove.CompressedImage / RawImage (protobuf, JSON)
    image_topic: /camera/color/image_raw/compressed
    clips: language_topic        # or: file | windows (window_s) | sidecar ({stem}.segments.json)
    language_topic: /instruction
    # A recorder killed mid-file leaves no footer: such files fail as truncated_mcap unless this is
    # true, in which case the messages before the damage are used and rows say media_truncated.
    allow_truncated: false
    embodiment: Robot hand
