"""Turn one shard's clips into manifest rows: sample, decode, resize, encode, caption."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ..config.recipe import DataRecipe, SourceConfig
from ..errors import ClipError, ClipSkipped
from ..manifest.schema import PROVENANCE_COLUMNS
from ..manifest.writer import write_shard
from ..media import encode_jpeg, resize_center_crop
from ..sampling import clip_rng, sample_positions
from ..sources import Source, build_source
from ..types import Clip


@dataclass
class ShardTask:
    index: int
    clips: list[tuple[int, Clip]]  # (index of the source in the recipe, clip)
    # clip position in the shard -> (reason, detail) decided by the executor (timeout, crash)
    forced: dict[int, tuple[str, str]] = field(default_factory=dict)
    attempt: int = 1  # 1 + how many earlier builds wrote this shard (see TRANSIENT_REASONS)


def clip_rows(recipe: DataRecipe, cfg: SourceConfig, source: Source, clip: Clip) -> list[dict[str, Any]]:
    """Rows for one clip, or ClipError. Frame choice depends only on (seed, source, clip_id, length)."""
    k = recipe.frames_for(cfg)
    rng = clip_rng(recipe.seed, clip.source, clip.clip_id)
    frames = source.read_frames(clip, lambda n: sample_positions(n, k, rng, recipe.window, recipe.short_clip))
    caption = recipe.template_for(cfg).format(
        embodiment=cfg.embodiment, text=clip.text, source=clip.source, clip_id=clip.clip_id
    ).strip()
    num_frames = int(clip.meta["num_frames"])  # set by the source once it has counted
    # provenance: per clip in meta["provenance"], per frame in meta["frame_provenance"][position]
    clip_prov, frame_prov = clip.meta.get("provenance", {}), clip.meta.get("frame_provenance", {})
    rows = []
    for frame in frames:
        prov = {**clip_prov, **frame_prov.get(frame.position, {})}
        jpeg = encode_jpeg(resize_center_crop(frame.image_bgr, recipe.image_size), recipe.jpeg_quality)
        rows.append({
            "sample_id": f"{clip.source}:{clip.clip_id}:{frame.frame_index}",
            "source": clip.source,
            "clip_id": clip.clip_id,
            "frame_index": frame.frame_index,
            "timestamp_s": round(frame.timestamp_s, 6),
            "caption": caption,
            "embodiment": cfg.embodiment,
            "text": clip.text,
            "image": jpeg,
            "width": recipe.image_size,
            "height": recipe.image_size,
            "image_sha256": hashlib.sha256(jpeg).hexdigest(),
            "media_path": clip.media_path,
            "media_frame": frame.media_frame,
            "clip_num_frames": num_frames,
            **{name: prov.get(name) for name in PROVENANCE_COLUMNS},
        })
    return rows


def error_row(clip: Clip, status: str, reason: str, detail: str) -> dict[str, str]:
    return {"source": clip.source, "clip_id": clip.clip_id, "status": status, "reason": reason,
            "detail": detail, "media_path": clip.media_path}


def run_shard(
    recipe: DataRecipe,
    out_dir: str,
    task: ShardTask,
    on_clip: Callable[[int], None] | None = None,
    sources: dict[int, Source] | None = None,
) -> dict[str, Any]:
    """Process every clip of a shard and write it; `on_clip(position)` is called before each clip."""
    sources = sources if sources is not None else {}
    rows, errors = [], []
    for pos, (src_index, clip) in enumerate(task.clips):
        if on_clip is not None:
            on_clip(pos)
        if pos in task.forced:
            errors.append(error_row(clip, "failed", *task.forced[pos]))
            continue
        if clip.reject is not None:
            errors.append(error_row(clip, *clip.reject))
            continue
        cfg = recipe.sources[src_index]
        if src_index not in sources:
            sources[src_index] = build_source(cfg)
        try:
            rows.extend(clip_rows(recipe, cfg, sources[src_index], clip))
        except ClipSkipped as e:
            errors.append(error_row(clip, "skipped", e.reason, e.detail))
        except ClipError as e:
            errors.append(error_row(clip, "failed", e.reason, e.detail))
        except Exception as e:  # noqa: BLE001 - one odd file must not end the build; counted, with its type
            errors.append(error_row(clip, "failed", "unexpected_error", f"{clip.media_path}: {type(e).__name__}: {e}"))
    return write_shard(out_dir, task.index, rows, errors, attempt=task.attempt)
