"""The small records that move between data stages."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

# The paper's image side: stored frames (recipes), training, the encoder's input and the probe's
# renders. One name, so a stage that follows the paper says so instead of typing the number.
PAPER_IMAGE_SIZE = 256


@dataclass(slots=True)
class Clip:
    """One annotated clip, before any media is opened.

    `media_path` is relative to the source's media root (it is what the manifest records);
    `text` is the clip's language (EPIC narration, SS-v2 label, Bridge instruction).
    Frame bounds are source-specific and live in `meta` (e.g. EPIC start/stop frames).
    """

    source: str
    clip_id: str
    media_path: str
    text: str
    meta: dict[str, Any] = field(default_factory=dict)
    # (status, reason, detail) when the clip is known bad before any media is opened (a malformed
    # annotation row, no language): it still flows through its shard so it is counted, not dropped.
    reject: tuple[str, str, str] | None = None


@dataclass(slots=True)
class Frame:
    """One decoded frame of a clip, as chosen by the sampler."""

    position: int  # 0-based position inside the clip
    frame_index: int  # the number the manifest reports (EPIC: 1-based annotation frame)
    timestamp_s: float  # seconds since the start of the clip
    media_frame: int  # index actually read from the media (video frame, tar member number, image rank)
    image_bgr: Any  # HxWx3 uint8, OpenCV channel order
