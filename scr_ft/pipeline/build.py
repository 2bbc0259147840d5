"""The build-dataset pipeline: recipe -> plan of clips -> shard tasks -> manifest folder.

The plan is every clip of every source, in recipe order and each source's own sorted order
(optionally a seeded subset). Shard i holds plan clips [i * clips_per_shard, (i+1) * clips_per_shard),
so shard contents depend on the recipe and the data only, not on workers or reruns.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
from pathlib import Path
from typing import Any

import yaml
from tqdm import tqdm

from ..config.recipe import DataRecipe
from ..errors import ManifestError
from ..io import write_bytes_atomic, write_json_atomic
from ..manifest import schema
from ..manifest.writer import finalize, read_shard_stats
from ..sources import build_source
from ..types import Clip
from .shard import ShardTask

BUILD_FILE = "build.json"  # written first: the plan the shards belong to (checked on --resume)


class BuildError(RuntimeError):
    pass


def plan_clips(recipe: DataRecipe) -> list[tuple[int, Clip]]:
    plan = []
    for i, cfg in enumerate(recipe.sources):
        clips = list(build_source(cfg).list_clips())
        if cfg.max_clips is not None and len(clips) > cfg.max_clips:
            # A seeded subset that grows monotonically with max_clips; plan order is kept.
            def rank(c: Clip) -> bytes:
                return hashlib.sha256(f"{recipe.seed}/subset/{c.source}/{c.clip_id}".encode()).digest()

            keep = {id(c) for c in sorted(clips, key=rank)[: cfg.max_clips]}
            clips = [c for c in clips if id(c) in keep]
        plan.extend((i, c) for c in clips)
    return plan


def _plan_sha256(plan: list[tuple[int, Clip]]) -> str:
    h = hashlib.sha256()
    for i, clip in plan:
        h.update(f"{i}\0{clip.clip_id}\0{clip.text}\n".encode())
    return h.hexdigest()


def build_dataset(
    recipe: DataRecipe,
    out_dir: str | Path,
    workers: int = 1,
    resume: bool = False,
    overwrite: bool = False,
    retry_failed: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Build (or finish) a manifest folder; returns the summary written to manifest.json."""
    out = Path(out_dir)
    log = (lambda msg: print(msg, file=sys.stderr)) if progress else (lambda msg: None)
    build_path = out / BUILD_FILE
    if out.exists() and any(out.iterdir()):
        if overwrite:
            for name in (schema.SHARD_DIR, schema.ERROR_DIR, schema.STATS_DIR):
                shutil.rmtree(out / name, ignore_errors=True)
            for name in (schema.SUMMARY_FILE, schema.RECIPE_FILE, BUILD_FILE):
                (out / name).unlink(missing_ok=True)
        elif not (resume or retry_failed):
            state = "a finished manifest" if (out / schema.SUMMARY_FILE).exists() else "a partial build"
            raise BuildError(f"{out} already holds {state}: pass --resume to finish it, --retry-failed to redo "
                             "failed clips, or --overwrite to start again")
        elif not build_path.is_file():
            raise BuildError(f"{out} is not empty and has no {BUILD_FILE}: not a manifest folder, refusing to write")

    log(f"planning clips of {len(recipe.sources)} source(s) ...")
    plan = plan_clips(recipe)
    per = recipe.clips_per_shard
    num_shards = (len(plan) + per - 1) // per
    build_info = {"recipe_sha256": recipe.sha256(), "plan_sha256": _plan_sha256(plan),
                  "num_clips": len(plan), "num_shards": num_shards}
    if build_path.is_file() and not overwrite:
        previous = json.loads(build_path.read_text())
        for key in ("recipe_sha256", "plan_sha256"):
            if previous.get(key) != build_info[key]:
                what = "the recipe" if key == "recipe_sha256" else "the clip list (annotations or media changed)"
                raise BuildError(f"{out}: {what} differs from the build being resumed; use --overwrite to rebuild")
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(build_path, build_info)
    write_bytes_atomic(out / schema.RECIPE_FILE, yaml.safe_dump(recipe.to_dict(), sort_keys=False).encode())

    pending = []
    for i in range(num_shards):
        stats = read_shard_stats(out, i)
        if stats is None or (retry_failed and stats["failed"] > 0):
            pending.append(ShardTask(i, plan[i * per : (i + 1) * per]))
    done = num_shards - len(pending)
    log(f"{len(plan)} clips in {num_shards} shards of {per}; {done} already complete, {len(pending)} to build "
        f"with {workers} worker(s)")
    if pending:
        (out / schema.SUMMARY_FILE).unlink(missing_ok=True)  # no longer describes the folder
    bar = tqdm(total=sum(len(t.clips) for t in pending), unit="clip", disable=not progress, desc=recipe.name)
    from ..executors import LocalExecutor  # executors import this package's shard runner

    executor = LocalExecutor(workers=workers, clip_timeout_s=recipe.clip_timeout_s)
    failures = executor.run(recipe, str(out), pending, on_clip_done=bar.update)
    bar.close()
    if failures:
        details = "\n".join(f"  shard {f.index}: {f.error.strip().splitlines()[-1]}" for f in failures)
        raise BuildError(f"{len(failures)} shard(s) failed; rerun with --resume to retry them:\n{details}")
    try:
        summary = finalize(out, num_shards, {
            "name": recipe.name,
            "recipe": recipe.to_dict(),
            **build_info,
            "seed": recipe.seed,
            "frames_per_clip": recipe.frames_per_clip,
            "window": recipe.window,
            "image_size": recipe.image_size,
        })
    except ManifestError as e:
        raise BuildError(str(e)) from e
    return summary


def format_summary(summary: dict[str, Any]) -> str:
    lines = [f"{summary['name']}: {summary['total_rows']} rows in {len(summary['shards'])} shards"]
    for source, c in summary["per_source"].items():
        lines.append(f"  {source}: {c['rows']} rows from {c['clips_ok']}/{c['clips']} clips")
        for kind in ("skipped", "failed"):
            if c[kind]:
                reasons = ", ".join(f"{r}={n}" for r, n in sorted(c[kind].items()))
                lines.append(f"    {kind}: {reasons}")
    return "\n".join(lines)
