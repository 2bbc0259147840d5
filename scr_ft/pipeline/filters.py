"""Recipe filters inside a clip: reject a frame, take the next one of the window's seeded order.

Every frame the sampler chose is measured (media/quality.py) and checked against the recipe's
`filters:` in a fixed order (blur, exposure, near_duplicates with scope clip). A rejected frame is
replaced by the next position of `sampling.replacement_order` that was not tried yet; the source
decodes the replacement positions it is asked for through its usual `read_frames`, so no source
knows about filters. The choice depends only on (seed, source, clip_id, clip length, the frames'
pixels): not on workers or shards. A clip keeps the frames that passed; a clip where none passed
is skipped with the reason of the filter that rejected most of its tried frames.

Near-duplicate removal across clips (scope source / dataset) is a pass after the build
(pipeline/dedup.py): rows are marked in `duplicate_of`, not replaced.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config.recipe import DataRecipe, Filters
from ..errors import ClipSkipped
from ..media import encode_jpeg, resize_center_crop
from ..media.quality import FrameQuality, frame_quality, hamming
from ..sampling import clip_rng, replacement_order, window_bounds
from ..types import Clip, Frame

FRAME_FILTERS = ("blur", "exposure", "near_duplicates")  # checked in this order
THUMBS_PER_REASON = 16  # rejected-frame thumbnails kept per shard and reason (counts are complete)
THUMB_SIZE = 96


@dataclass
class Candidate:
    frame: Frame
    image: np.ndarray  # image_size x image_size BGR: what the row stores
    quality: FrameQuality


def caption_rejection(filters: Filters, clip: Clip) -> ClipSkipped | None:
    rule = filters.caption
    words = len(clip.text.split())
    if rule is None or words >= rule.min_words:
        return None
    return ClipSkipped("caption", f"{clip.clip_id}: text {clip.text!r} has {words} word(s), "
                                  f"filters.caption.min_words is {rule.min_words}")


def frame_rejection(filters: Filters, q: FrameQuality, kept: list[Candidate]) -> tuple[str, str] | None:
    """(filter, measured value) of the first filter that rejects the frame, or None."""
    if filters.blur is not None and q.laplacian_var < filters.blur.min_laplacian_var:
        return "blur", f"laplacian_var {q.laplacian_var:.1f} < {filters.blur.min_laplacian_var:g}"
    e = filters.exposure
    if e is not None and not e.min_mean <= q.mean_luma <= e.max_mean:
        return "exposure", f"mean {q.mean_luma:.1f} outside [{e.min_mean:g}, {e.max_mean:g}]"
    d = filters.near_duplicates
    if d is not None and d.scope == "clip":
        for other in kept:
            dist = hamming(q.phash, other.quality.phash)
            if dist <= d.phash_hamming:
                return "near_duplicates", f"phash {dist} bits from frame {other.frame.frame_index}"
    return None


class RejectLog:
    """One shard's rejected frames: counts per source and filter, and a few thumbnails per filter."""

    def __init__(self) -> None:
        self.counts: dict[str, dict[str, Any]] = {}
        self.thumbs: list[dict[str, Any]] = []
        self._thumbs_per_reason: Counter = Counter()

    def _entry(self, source: str) -> dict[str, Any]:
        return self.counts.setdefault(source, {"rejected_frames": {}, "replacement_frames": 0})

    def reject(self, clip: Clip, cand: Candidate, reason: str, detail: str) -> None:
        bucket = self._entry(clip.source)["rejected_frames"]
        bucket[reason] = bucket.get(reason, 0) + 1
        if self._thumbs_per_reason[reason] < THUMBS_PER_REASON:
            self._thumbs_per_reason[reason] += 1
            self.thumbs.append({
                "source": clip.source, "clip_id": clip.clip_id, "frame_index": cand.frame.frame_index,
                "reason": reason, "detail": detail,
                "image": encode_jpeg(resize_center_crop(cand.image, THUMB_SIZE), 90),
            })

    def replaced(self, clip: Clip, n: int) -> None:
        if n:
            self._entry(clip.source)["replacement_frames"] += n


def measure(frame: Frame, image_size: int) -> Candidate:
    image = resize_center_crop(frame.image_bgr, image_size)
    return Candidate(frame, image, frame_quality(image))


def select_frames(recipe: DataRecipe, k: int, clip: Clip, first: list[Frame],
                  read: Callable[[list[int]], list[Frame]], log: RejectLog | None) -> list[Candidate]:
    """The frames of the clip that pass the recipe's frame filters, first choices replaced as needed.

    `first` is what the sampler chose (already decoded); `read(positions)` decodes more positions.
    Returns them sorted by position; raises ClipSkipped when none passes.
    """
    filters = recipe.filters
    batch = [measure(f, recipe.image_size) for f in first]
    if not filters.frame_filters_on():
        return batch
    want = len(first)  # a clip shorter than k yields all its frames, as without filters
    kept: list[Candidate] = []
    tried: set[int] = set()
    why: Counter = Counter()
    order: list[int] | None = None
    while True:
        for cand in batch:
            tried.add(cand.frame.position)
            verdict = frame_rejection(filters, cand.quality, kept)
            if verdict is None:
                kept.append(cand)
            else:
                why[verdict[0]] += 1
                if log is not None:
                    log.reject(clip, cand, *verdict)
        missing = want - len(kept)
        budget = filters.max_frames_tried - len(tried)
        if missing <= 0 or budget <= 0:
            break
        if order is None:
            bounds = window_bounds(int(clip.meta["num_frames"]), recipe.window, k, recipe.short_clip)
            order = replacement_order(bounds, [f.position for f in first],
                                      clip_rng(recipe.seed, clip.source, clip.clip_id, "replacements"))
        nxt = [p for p in order if p not in tried][: min(missing, budget)]
        if not nxt:
            break
        batch = [measure(f, recipe.image_size) for f in read(sorted(nxt))]
    if log is not None:
        log.replaced(clip, sum(1 for c in kept if c.frame.position not in {f.position for f in first}))
    if not kept:
        reason = max(FRAME_FILTERS, key=lambda r: (why[r], -FRAME_FILTERS.index(r)))
        counts = ", ".join(f"{r}={why[r]}" for r in FRAME_FILTERS if why[r])
        raise ClipSkipped(reason, f"{clip.media_path}: none of the {len(tried)} frame(s) tried passed the "
                                  f"filters ({counts})")
    return sorted(kept, key=lambda c: c.frame.position)
