"""On-disk layout of a manifest folder (format version 1).

    <out>/
      manifest.json               summary, written last: counts, failures by reason, shard list
      recipe.yaml                 the resolved recipe the build ran with
      shards/shard-00000.parquet  rows (ROW_SCHEMA): one row per sampled frame
      errors/shard-00000.parquet  one row per skipped or failed clip (ERROR_SCHEMA)
      stats/shard-00000.json      per-shard counts; written after both parquet files, so its
                                  presence marks the shard complete (resume skips it)

A shard holds the rows of a fixed, contiguous run of clips of the build plan, so its contents
do not depend on the number of workers. Every file is written to a temporary name and renamed.
"""

from __future__ import annotations

import pyarrow as pa

FORMAT_VERSION = 1

SUMMARY_FILE = "manifest.json"
RECIPE_FILE = "recipe.yaml"
SHARD_DIR = "shards"
ERROR_DIR = "errors"
STATS_DIR = "stats"
SHARD_PATTERN = "shard-{index:05d}.parquet"
STATS_PATTERN = "shard-{index:05d}.json"

SOURCES = ("epic_kitchens_100", "ssv2", "bridge_v2", "lerobot", "mcap")

# Where a robot-log frame came from, beyond media_path/media_frame. Null for the sources that have
# no such notion (EPIC-KITCHENS, SS-v2, Bridge raw); sources fill them through Clip.meta (see shard.py).
PROVENANCE_COLUMNS = ("stream", "episode_index", "log_time_ns", "media_truncated")

ROW_SCHEMA = pa.schema(
    [
        pa.field("sample_id", pa.string(), nullable=False),  # "<source>:<clip_id>:<frame_index>", stable
        pa.field("source", pa.string(), nullable=False),
        pa.field("clip_id", pa.string(), nullable=False),  # EPIC narration_id, SS-v2 id, Bridge traj path
        pa.field("frame_index", pa.int64(), nullable=False),  # EPIC: 1-based annotation frame; else 0-based
        pa.field("timestamp_s", pa.float64(), nullable=False),  # seconds since the clip's first frame
        pa.field("caption", pa.string(), nullable=False),  # embodiment prefix + clip text
        pa.field("embodiment", pa.string(), nullable=False),
        pa.field("text", pa.string(), nullable=False),  # the clip text without prefix
        pa.field("image", pa.binary(), nullable=False),  # JPEG, image_size x image_size, RGB
        pa.field("width", pa.int32(), nullable=False),
        pa.field("height", pa.int32(), nullable=False),
        pa.field("image_sha256", pa.string(), nullable=False),  # of the JPEG bytes (exact dedup)
        pa.field("media_path", pa.string(), nullable=False),  # relative to the source's media root
        pa.field("media_frame", pa.int64(), nullable=False),  # frame read from the media file
        pa.field("clip_num_frames", pa.int64(), nullable=False),
        pa.field("stream", pa.string(), nullable=True),  # LeRobot camera key / MCAP image topic
        pa.field("episode_index", pa.int64(), nullable=True),  # LeRobot episode_index
        pa.field("log_time_ns", pa.int64(), nullable=True),  # MCAP message log time (ns, the file's clock)
        pa.field("media_truncated", pa.bool_(), nullable=True),  # MCAP: read from the readable part of a cut file
    ],
    metadata={"scr_ft_format_version": str(FORMAT_VERSION)},
)

ERROR_SCHEMA = pa.schema(
    [
        pa.field("source", pa.string(), nullable=False),
        pa.field("clip_id", pa.string(), nullable=False),
        pa.field("status", pa.string(), nullable=False),  # "skipped" (a rule) or "failed" (bad data)
        pa.field("reason", pa.string(), nullable=False),  # short code, counted in manifest.json
        pa.field("detail", pa.string(), nullable=False),  # human-readable, names the file
        pa.field("media_path", pa.string(), nullable=False),
    ]
)


def shard_name(index: int) -> str:
    return SHARD_PATTERN.format(index=index)


def stats_name(index: int) -> str:
    return STATS_PATTERN.format(index=index)
