"""MCAP robot recordings: the image messages of one topic, cut into clips, located by log time.

Image channels read (schema encoding / message encoding / schema name):
  - ros2msg / cdr / sensor_msgs/msg/CompressedImage   (format jpeg | png | webp ...)
  - ros2msg / cdr / sensor_msgs/msg/Image             (rgb8, bgr8, rgba8, bgra8, mono8, mono16)
  - protobuf / protobuf, jsonschema / json: foxglove.CompressedImage and foxglove.RawImage
Anything else on the image topic (foxglove.CompressedVideo, depth images, ROS 1 bags...) fails
the clip as `unsupported_encoding`, naming what was found: nothing is guessed.

A recording is cut into clips by `clips`:
  - `file`: the whole recording is one clip;
  - `windows`: consecutive `window_s` windows from the recording's first message;
  - `language_topic`: a segment starts at each instruction message (std_msgs/msg/String, or JSON
    `{"data": ...}`) and runs to the next different one (re-published identical instructions are
    merged) or to the end of the recording;
  - `sidecar`: a JSON file beside the recording, `[{"start_ns", "stop_ns", "text"}]` in log time.

A clip's frames are the topic's messages whose log time lies in the clip, in log-time order
(ties in file order); `frame_index` is the 0-based position in the clip, `media_frame` the rank
of the message on its topic in the whole file, `timestamp_s` the seconds since the clip's first
frame, and the row's `log_time_ns` the message's own log time.

Truncated files (a recorder killed mid-write: no footer or summary) fail as `truncated_mcap`
unless `allow_truncated: true`, in which case the messages before the damage are read by a
streaming pass and the rows say `media_truncated = true`.
"""

from .pixels import message_image
from .schemas import IMAGE_SCHEMAS
from .source import McapSource

__all__ = ["IMAGE_SCHEMAS", "McapSource", "message_image"]
