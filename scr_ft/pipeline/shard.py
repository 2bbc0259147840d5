"""Turn one shard's clips into manifest rows: sample, decode, resize, encode, caption."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import unicodedata
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from .. import fs
from ..config.recipe import DataRecipe, SourceConfig, parse_recipe
from ..errors import ClipError, ClipSkipped
from ..fs import RemoteChanged, RemoteReadError, deadline, pinning, pinning_on
from ..manifest.schema import LICENSE_COLUMNS, PROVENANCE_COLUMNS
from ..manifest.writer import write_shard
from ..media import encode_jpeg
from ..media.image import max_image_pixels
from ..sampling import clip_rng, sample_positions
from ..sources import Source, build_source
from ..types import Clip
from .filters import RejectLog, caption_rejection, select_frames


@dataclass
class ShardTask:
    index: int
    clips: list[tuple[int, Clip]]  # (index of the source in the recipe, clip)
    # clip position in the shard -> (reason, detail) decided by the executor (timeout, crash)
    forced: dict[int, tuple[str, str]] = field(default_factory=dict)
    attempt: int = 1  # 1 + how many earlier builds wrote this shard (see TRANSIENT_REASONS)
    # url -> (info, bytes) of the clips' small remote files, fetched ahead by the build's coordinator
    held: dict[str, tuple[dict | None, bytes]] = field(default_factory=dict, repr=False)


def positions_chooser(recipe: DataRecipe, cfg: SourceConfig, clip: Clip) -> Callable[[int], list[int]]:
    """The sampler for one clip; a fresh generator per call, so every call returns the same positions."""
    k = recipe.frames_for(cfg)
    return lambda n: sample_positions(n, k, clip_rng(recipe.seed, clip.source, clip.clip_id), recipe.window,
                                      recipe.short_clip)


def text_fault(text: str) -> str | None:
    """What makes `text` unfit for a caption or a clip id: a control character (NUL, ESC, a tab or
    newline inside it...), a lone surrogate (a JSON escape; not writable as UTF-8), or U+FFFD (what
    a reader decoding with errors="replace", such as Bridge's lang.txt, makes of bytes that are not
    UTF-8)."""
    for i, ch in enumerate(text):
        if ch == "\ufffd":
            return f"undecodable bytes (U+FFFD) at character {i}"
        kind = unicodedata.category(ch)
        if kind in ("Cc", "Cs"):
            return f"{'control character' if kind == 'Cc' else 'lone surrogate'} U+{ord(ch):04X} at character {i}"
    return None


def check_caption(clip: Clip, caption: str) -> None:
    """Every source's caption passes here before its media is opened.

    Raises:
        ClipError: `bad_caption`, naming the clip (and its annotation row) and the character.
    """
    for what, text in (("text", clip.text), ("caption", caption)):
        fault = text_fault(text)
        if fault is not None:
            where = clip.meta.get("row") or clip.clip_id
            shown = text if len(text) <= 80 else text[:77] + "..."
            raise ClipError("bad_caption", f"{where}: {what} has {fault}: {shown!r}")


def clip_rows(recipe: DataRecipe, cfg: SourceConfig, source: Source, clip: Clip,
              rejected: RejectLog | None = None) -> list[dict[str, Any]]:
    """Rows for one clip, or ClipError. Frame choice depends only on (seed, source, clip_id, length)
    and, with recipe filters, on the frames' pixels (see pipeline/filters.py)."""
    k = recipe.frames_for(cfg)
    caption = recipe.template_for(cfg).format(
        embodiment=cfg.embodiment, text=clip.text, source=clip.source, clip_id=clip.clip_id
    ).strip()
    check_caption(clip, caption)
    skip = caption_rejection(recipe.filters, clip)
    if skip is not None:
        raise skip
    # provenance: per clip in meta["provenance"], per frame in meta["frame_provenance"][position];
    # a source sets them on each read, so replacement reads add to what the first read gave
    frame_prov: dict[int, dict[str, Any]] = {}

    def read(choose) -> list:
        frames = source.read_frames(clip, choose)
        frame_prov.update(clip.meta.get("frame_provenance", {}))
        return frames

    first = read(positions_chooser(recipe, cfg, clip))
    chosen = select_frames(recipe, k, clip, first, lambda positions: read(lambda n: positions), rejected)
    num_frames = int(clip.meta["num_frames"])  # set by the source once it has counted
    clip_prov = clip.meta.get("provenance", {})
    # where the clip's annotation came from ("EPIC_100_train.csv:12", "train.json[3]"), else its media file
    origin = {**source.row_terms(), "source_file": clip.meta.get("row") or clip.media_path}
    rows = []
    for cand in chosen:
        frame, q = cand.frame, cand.quality
        prov = {**clip_prov, **frame_prov.get(frame.position, {})}
        jpeg = encode_jpeg(cand.image, recipe.jpeg_quality)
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
            "phash": q.phash,
            "laplacian_var": q.laplacian_var,
            "mean_luma": q.mean_luma,
            "duplicate_of": None,  # set by the near-duplicate pass after the build (scope source/dataset)
            **{name: origin[name] for name in LICENSE_COLUMNS},
        })
    return rows


def _writable(text: str) -> str:
    """`text` with lone surrogates (a JSON escape such as "\\ud800") spelled out, so that the
    errors/ row of the clip they broke can still be written as UTF-8."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def error_row(clip: Clip, status: str, reason: str, detail: str) -> dict[str, str]:
    return {"source": clip.source, "clip_id": _writable(clip.clip_id), "status": status, "reason": reason,
            "detail": _writable(detail), "media_path": _writable(clip.media_path)}


def run_shard(
    recipe: DataRecipe,
    out_dir: str,
    task: ShardTask,
    on_clip: Callable[[int], None] | None = None,
    sources: dict[int, Source] | None = None,
) -> dict[str, Any]:
    """Process every clip of a shard and write it; `on_clip(position)` is called before each clip."""
    with (max_image_pixels(recipe.max_image_pixels), fs.remembering(), fs.holding(task.held),
          fs.recording() as versions):  # one lookup per remote file; none for those fetched ahead
        return _run_shard(recipe, out_dir, task, on_clip, sources if sources is not None else {}, versions)


def _run_shard(recipe: DataRecipe, out_dir: str, task: ShardTask, on_clip: Callable[[int], None] | None,
               sources: dict[int, Source], versions: dict[str, tuple]) -> dict[str, Any]:
    rows, errors, rejected = [], [], RejectLog()
    planned: dict[int, list] = {}
    for pos, (src_index, clip) in enumerate(task.clips):
        if pos not in task.forced and clip.reject is None:
            planned.setdefault(src_index, []).append((clip, positions_chooser(recipe, recipe.sources[src_index], clip)))
    for src_index, entries in planned.items():
        if src_index not in sources:
            sources[src_index] = build_source(recipe.sources[src_index])
        sources[src_index].output_size = recipe.image_size
        sources[src_index].plan(entries)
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
            with deadline(recipe.clip_timeout_s):  # inline too: a stalled store cannot hold the clip forever
                rows.extend(clip_rows(recipe, cfg, sources[src_index], clip, rejected))
        except ClipSkipped as e:
            errors.append(error_row(clip, "skipped", e.reason, e.detail))
        except ClipError as e:
            errors.append(error_row(clip, "failed", e.reason, e.detail))
        except RemoteChanged as e:  # two versions of one file: never mixed into rows (--retry-failed reads it anew)
            errors.append(error_row(clip, "failed", "remote_changed", str(e)))
        except RemoteReadError as e:  # the store kept failing after the retries: a later --resume tries again
            errors.append(error_row(clip, "failed", "remote_read", str(e)))
        except Exception as e:  # noqa: BLE001 - one odd file must not end the build; counted, with its type
            errors.append(error_row(clip, "failed", "unexpected_error", f"{clip.media_path}: {type(e).__name__}: {e}"))
    return write_shard(out_dir, task.index, rows, errors, rejected=rejected.thumbs, filter_counts=rejected.counts,
                       attempt=task.attempt, versions=versions)


class ShardWork:
    """`run_shard` for one recipe and output folder, in the form executors take (executors/base.py).

    Pickled into worker processes and Ray tasks as plain data: the recipe as a dict, re-validated
    on the other side (its paths are absolute already). Each process keeps its own sources open
    between shards.
    """

    def __init__(self, recipe: DataRecipe, out_dir: str):
        self.recipe_data, self.out_dir, self.clip_timeout_s = recipe.to_dict(), out_dir, recipe.clip_timeout_s
        self._recipe: DataRecipe | None = recipe
        self._sources: dict[int, Source] = {}
        self._ahead_sources: dict[int, Source] = {}  # the coordinator's, for `ahead` (no file opened)
        self._versions: dict[str, tuple] = {}

    def __getstate__(self) -> dict[str, Any]:
        return {"recipe_data": self.recipe_data, "out_dir": self.out_dir, "clip_timeout_s": self.clip_timeout_s}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state, _recipe=None, _sources={}, _ahead_sources={}, _versions={})

    def prepare(self) -> None:
        if self._recipe is None:
            self._recipe = parse_recipe(self.recipe_data, "<worker>", base_dir=None, check_paths=False)

    def ahead(self, task: ShardTask) -> ShardTask:
        """`task` with its clips' small remote files fetched (`held`), for the worker that takes
        it: what a coordinator does in a thread while its workers decode other shards. The
        workers of a build whose files are all small then make no request (and no store client:
        ~0.7 s of CPU each on s3). Nothing remote: the task itself."""
        self.prepare()
        if task.held or not any(fs.is_remote(cfg.media) for cfg in self._recipe.sources):
            return task
        files: list[tuple[str, dict | None, bool]] = []
        for pos, (src_index, clip) in enumerate(task.clips):
            if pos in task.forced or clip.reject is not None:
                continue
            cfg = self._recipe.sources[src_index]
            source = self._ahead_sources.get(src_index) or self._ahead_sources.setdefault(src_index, build_source(cfg))
            files.extend(source.inputs(clip, positions_chooser(self._recipe, cfg, clip)))  # no I/O: threads share it
        held = fs.fetch_ahead(files)
        return dataclasses.replace(task, held=held) if held else task

    def __call__(self, task: ShardTask, on_clip: Callable[[int], None] | None = None) -> dict[str, Any]:
        self.prepare()
        # one version of each remote file for all the shards this process reads (inline: the build's)
        with contextlib.nullcontext() if pinning_on() else pinning(self._versions):
            return run_shard(self._recipe, self.out_dir, task, on_clip, self._sources)
