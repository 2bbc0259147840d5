"""The build-dataset pipeline: recipe -> plan of clips -> shard tasks -> manifest folder.

The plan is every clip of every source, in recipe order and each source's own sorted order
(optionally a seeded subset). Shard i holds plan clips [i * clips_per_shard, (i+1) * clips_per_shard),
so shard contents depend on the recipe and the data only, not on the executor, its workers, or
reruns. A sliced executor (job `job_index` of `num_jobs`, e.g. one SLURM array task) builds the
shards j with j % num_jobs == job_index and leaves the summary to `merge_manifests`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import shutil
import sys
from pathlib import Path
from typing import Any

import yaml
from tqdm import tqdm

from .. import fs
from ..config.recipe import DataRecipe, parse_recipe
from ..errors import ManifestError
from ..executors import Executor, LocalExecutor
from ..fs import Folder, RemoteReadError, pinning
from ..lock import LOCK_FILE, FolderLock, remove_leftovers
from ..manifest import schema
from ..manifest.writer import BUILD_FILE, PENDING_FILE, PostPass, finalize, read_shard_stats
from ..sources import build_source
from ..types import Clip
from .shard import ShardTask, ShardWork, text_fault


class BuildError(RuntimeError):
    exit_code = 2  # bad input (scr_ft.errors.EXIT_BAD_INPUT)


# failures of the machine, not of the clip: `--resume` redoes a shard holding one, up to this many
# attempts in all, after which they stay recorded as failures
TRANSIENT_REASONS = ("worker_crashed", "timeout", "remote_read")
MAX_SHARD_ATTEMPTS = 3


def transient_failures(stats: dict[str, Any]) -> int:
    return sum(n for c in stats.get("counts", {}).values() for r, n in c.get("failed", {}).items()
               if r in TRANSIENT_REASONS)


def _slice_lock_name(job_index: int, num_jobs: int) -> str:
    return f".scr-ft.slice-{job_index}-of-{num_jobs}.lock"


def _is_bookkeeping(name: str) -> bool:
    """Lock files and temporary files of (dead) writers: not content of the folder."""
    return name == LOCK_FILE or (name.startswith(".scr-ft.") and name.endswith(".lock")) \
        or fs.tmp_owner(name) is not None


def _lock_build(out: Folder, executor: Executor | None, what: str) -> list:
    """Hold the folder for this build (local folders; object stores have no locks).

    Returns the held locks; raises LockHeld naming the holder.
    """
    if not out.is_local:
        print(f"warning: {out.location} is not a local folder: no lock keeps a second build out of it",
              file=sys.stderr)
        return []
    sliced = executor is not None and executor.sliced
    held = [FolderLock(out.root, what, shared=sliced).acquire()]
    try:
        if sliced:
            held.append(FolderLock(out.root, f"{what} (slice {executor.job_index} of {executor.num_jobs})",
                                   name=_slice_lock_name(executor.job_index, executor.num_jobs)).acquire())
    except BaseException:
        for lock in held:
            lock.release()
        raise
    # under the exclusive lock nobody else lives, so every temporary file is stale
    for rel in ("", *schema.DATA_DIRS):
        remove_leftovers(Path(out.root) / rel, all_dead=not sliced)
    return held


def check_clip_ids(clips: list[Clip], first: dict[tuple[str, str], Clip]) -> None:
    """Fail every clip whose (source, clip_id) an earlier clip already has (`first`, updated in
    place), and every clip id holding a control character or a lone surrogate (`malformed_row`).

    Rows are keyed by `source:clip_id:frame`: a second clip of the same id would give rows that
    collide with the first's and be counted as the same clip. The first in plan order keeps the id.
    """
    for clip in clips:
        fault = text_fault(clip.clip_id)
        if fault is not None:
            clip.reject = ("failed", "malformed_row",
                           f"{clip.meta.get('row') or 'clip'}: clip id {clip.clip_id!r} has {fault}")
            continue
        key = (clip.source, clip.clip_id)
        if key not in first:
            first[key] = clip
            continue
        where = clip.meta.get("row") or clip.clip_id
        earlier = first[key].meta.get("row")
        clip.reject = ("failed", "duplicate_clip_id",
                       f"{where}: clip id {clip.clip_id!r} is listed again{f' (first at {earlier})' if earlier else ''}")


def plan_clips(recipe: DataRecipe) -> list[tuple[int, Clip]]:
    plan = []
    first: dict[tuple[str, str], Clip] = {}
    for i, cfg in enumerate(recipe.sources):
        try:
            with fs.remembering():  # a source's listing answers its later lookups
                clips = list(build_source(cfg).list_clips())
        except RemoteReadError as e:  # a listing or an annotation the store failed to give: no smaller plan
            raise BuildError(f"sources[{i}] ({cfg.kind}): planning stopped, a remote read failed: {e}; nothing "
                             "was written, run again once the store answers") from e
        if cfg.max_clips is not None and len(clips) > cfg.max_clips:
            # A seeded subset that grows monotonically with max_clips; plan order is kept.
            def rank(c: Clip) -> bytes:
                return hashlib.sha256(f"{recipe.seed}/subset/{c.source}/{c.clip_id}".encode("utf-8", "surrogatepass")
                                      ).digest()

            keep = {id(c) for c in sorted(clips, key=rank)[: cfg.max_clips]}
            clips = [c for c in clips if id(c) in keep]
        check_clip_ids(clips, first)
        plan.extend((i, c) for c in clips)
    return plan


def _plan_sha256(plan: list[tuple[int, Clip]]) -> str:
    h = hashlib.sha256()
    for i, clip in plan:
        # surrogatepass: a lone surrogate from a JSON escape is refused per clip later, not here
        h.update(f"{i}\0{clip.clip_id}\0{clip.text}\n".encode("utf-8", "surrogatepass"))
    return h.hexdigest()


def _prepare_folder(out: Folder, overwrite: bool, resume: bool) -> None:
    if not [n for n in out.list("") if not _is_bookkeeping(n)]:
        return  # empty, or only a lock and the leftovers of a build killed before build.json
    if overwrite:
        for name in schema.DATA_DIRS:
            out.delete_dir(name)
        for name in (schema.SUMMARY_FILE, schema.RECIPE_FILE, schema.CARD_FILE, PENDING_FILE, BUILD_FILE):
            out.delete(name)
    elif not resume:
        state = "a finished manifest" if out.is_file(schema.SUMMARY_FILE) else "a partial build"
        raise BuildError(f"{out.location} already holds {state}: pass --resume to finish it, --retry-failed to "
                         "redo failed clips, or --overwrite to start again")
    elif not out.is_file(BUILD_FILE):
        raise BuildError(f"{out.location} is not empty and has no {BUILD_FILE}: not a manifest folder, "
                         "refusing to write")


def _write_build_info(out: Folder, recipe: DataRecipe, build_info: dict[str, Any]) -> None:
    if out.is_file(BUILD_FILE):
        previous = json.loads(out.read_text(BUILD_FILE))
        for key in ("recipe_sha256", "plan_sha256"):
            if previous.get(key) != build_info[key]:
                what = "the recipe" if key == "recipe_sha256" else "the clip list (annotations or media changed)"
                raise BuildError(f"{out.location}: {what} differs from the build being resumed; use --overwrite "
                                 "to rebuild")
    out.mkdir()
    out.write_json_atomic(BUILD_FILE, build_info)
    out.write_bytes_atomic(schema.RECIPE_FILE, yaml.safe_dump(recipe.to_dict(), sort_keys=False).encode())


def build_dataset(
    recipe: DataRecipe,
    out_dir: str | Path,
    executor: Executor | None = None,
    *,
    workers: int | None = None,
    resume: bool = False,
    overwrite: bool = False,
    retry_failed: bool = False,
    progress: bool = True,
) -> dict[str, Any] | None:
    """Build (or finish) a manifest folder; returns the summary written to manifest.json.

    `executor` runs the shards (default `LocalExecutor(workers)`; `workers` is that shorthand
    only). A sliced executor (one job of several, e.g. a SLURM array task) builds only its shards
    and returns None; `merge_manifests` then writes the summary.
    """
    if executor is not None and workers is not None:
        raise ValueError("build_dataset: pass workers to the executor, not beside it")
    executor = executor or LocalExecutor(1 if workers is None else workers)
    if str(out_dir).split("://", 1)[0].lower() in ("http", "https"):
        raise BuildError(f"--out {out_dir}: http(s) locations are read-only here; write the manifest to a local "
                         "folder, s3:// or gs:// (and serve it over http from there)")
    log = (lambda msg: print(msg, file=sys.stderr)) if progress else (lambda msg: None)
    try:  # rejected credentials, an unknown bucket: one error naming the output, nothing started
        out = Folder(out_dir)
        created = not out.exists()
        held = _lock_build(out, executor, "build-dataset")
    except OSError as e:
        raise BuildError(f"--out {out_dir}: cannot be used as the output folder ({e})") from e
    try:
        with pinning():  # the versions the plan saw are the versions every inline read must get
            return _build_locked(recipe, out, executor, resume, overwrite, retry_failed, log, progress)
    finally:
        if created and out.is_local and all(_is_bookkeeping(n) for n in out.list("")):
            shutil.rmtree(out.root, ignore_errors=True)  # failed before writing anything: leave no folder
        for lock in reversed(held):
            lock.release()


def _check_versions(out: Folder, kept: list[int]) -> None:
    """A resumed build keeps shards built from remote files (their versions in the shard stats):
    if one of those files changed since, the finished dataset would mix two versions of the data,
    so it is refused (design: refuse, never rebuild silently) naming the file."""
    recorded: dict[str, tuple] = {}
    for i in kept:
        for url, v in ((read_shard_stats(out, i) or {}).get("versions") or {}).items():
            recorded.setdefault(url, tuple(v))
    if not recorded:
        return
    with fs.remembering():
        for url, was in recorded.items():
            try:
                found = fs.info(url)
            except RemoteReadError as e:
                raise BuildError(f"--resume: cannot check that {url} is the version the finished shards were "
                                 f"built from ({e}); run again once the store answers") from e
            now = fs.version_of(found) if found is not None else None
            if now != was:
                raise BuildError(f"--resume: {url} changed since the finished shards read it (was {list(was)}, now "
                                 f"{list(now) if now else 'gone'}): resuming would mix two versions of the data; "
                                 "rebuild with --overwrite")


def _build_locked(recipe, out, executor: Executor, resume, overwrite, retry_failed, log, progress):
    sliced = executor.sliced
    # jobs of one array share the folder: each may find the others' build.json
    _prepare_folder(out, overwrite and not sliced, resume or retry_failed or sliced)

    log(f"planning clips of {len(recipe.sources)} source(s) ...")
    work = ShardWork(recipe, out.location)
    with executor.starting(work):  # workers start up (import, parse the recipe) while the plan is made
        plan = plan_clips(recipe)
        pending = _pending_shards(recipe, out, executor, plan, retry_failed, log)
        # the work carries the recipe's clip_timeout_s: the executor's default limit
        bar = tqdm(total=sum(len(t.clips) for t in pending), unit="clip", disable=not progress, desc=recipe.name)
        failures = executor.run(work, pending, on_clip_done=bar.update)
        bar.close()
    if failures:
        details = "\n".join(f"  shard {f.index}: {f.error.strip().splitlines()[-1]}" for f in failures)
        raise BuildError(f"{len(failures)} shard(s) failed after retries; rerun with --resume to retry them:\n{details}")
    if sliced:
        log(f"job {executor.job_index} of {executor.num_jobs}: done; when every job is done: scr-ft merge-manifests "
            f"{out.location}")
        return None
    try:
        summary = finalize(out, post_pass=_post_pass(recipe, log))
    except ManifestError as e:
        raise BuildError(str(e)) from e
    check_usable(summary, out.location)
    return summary


def _pending_shards(recipe, out, executor: Executor, plan: list[tuple[int, Clip]], retry_failed, log) -> list[ShardTask]:
    """Write (or check) build.json for `plan`; the shards of this job still to build."""
    sliced = executor.sliced
    per = recipe.clips_per_shard
    num_shards = (len(plan) + per - 1) // per
    build_info = {
        "name": recipe.name, "recipe": recipe.to_dict(), "recipe_sha256": recipe.sha256(),
        "plan_sha256": _plan_sha256(plan), "num_clips": len(plan), "num_shards": num_shards,
        "seed": recipe.seed, "frames_per_clip": recipe.frames_per_clip, "window": recipe.window,
        "image_size": recipe.image_size,
    }
    # slices of one array start together: one at a time checks and writes build.json
    setup = FolderLock(out.root, "build setup", name=".scr-ft.setup.lock", wait=True) if sliced and out.is_local \
        else contextlib.nullcontext()
    with setup:
        _write_build_info(out, recipe, build_info)
    mine = [i for i in range(num_shards) if executor.owns(i)]
    pending = []
    for i in mine:
        stats = read_shard_stats(out, i)
        attempt = int(stats.get("attempt", 1)) + 1 if stats else 1
        if stats is None or (retry_failed and stats["failed"] > 0) or \
                (transient_failures(stats) and attempt <= MAX_SHARD_ATTEMPTS):
            pending.append(ShardTask(i, plan[i * per : (i + 1) * per], attempt=attempt))
    _check_versions(out, [i for i in mine if i not in {t.index for t in pending}])
    scope = f"job {executor.job_index} of {executor.num_jobs}: " if sliced else ""
    log(f"{len(plan)} clips in {num_shards} shards of {per}; {scope}{len(mine) - len(pending)} already complete, "
        f"{len(pending)} to build ({executor.describe()})")
    if pending:
        out.delete(schema.SUMMARY_FILE)  # no longer describes the folder
    return pending


def check_usable(summary: dict[str, Any], location: str) -> None:
    """A build that yields no row at all is a failure, not an empty success.

    Raises:
        BuildError: naming why every clip was dropped.
    """
    if summary["total_rows"] > 0:
        return
    if not summary.get("num_clips"):
        raise BuildError(f"{location}: the recipe's sources list no clip at all (empty annotations, or no "
                         "media where the recipe points); nothing was built")
    reasons: dict[str, int] = {}
    for c in summary["per_source"].values():
        for kind in ("skipped", "failed"):
            for r, n in c[kind].items():
                reasons[f"{kind} {r}"] = reasons.get(f"{kind} {r}", 0) + n
    why = ", ".join(f"{r}={n}" for r, n in sorted(reasons.items()))
    raise BuildError(f"{location}: all {summary['num_clips']} clips failed or were skipped ({why}); the manifest "
                     f"has 0 rows. See why per clip: scr-ft inspect {location} (errors/)")


def _post_pass(recipe: DataRecipe, log=lambda msg: None) -> PostPass | None:
    """The near-duplicate pass across clips, when the recipe asks for one (see dedup.py)."""
    rule = recipe.filters.near_duplicates
    if rule is None or rule.scope == "clip":
        return None
    from .dedup import mark_near_duplicates

    def run(folder: Folder, all_stats: list[dict[str, Any]]) -> list[dict[str, Any]]:
        log(f"marking near duplicates (phash within {rule.phash_hamming} bits, scope {rule.scope}) ...")
        return mark_near_duplicates(folder, all_stats, rule.phash_hamming, rule.scope)

    return run


def merge_manifests(out_dir: str | Path) -> dict[str, Any]:
    """After sliced jobs: check every shard is present, complete and intact; mark near duplicates
    across shards if the recipe asks; write manifest.json."""
    out = Folder(out_dir)
    post_pass = None
    if out.is_file(BUILD_FILE):
        recipe_data = json.loads(out.read_text(BUILD_FILE)).get("recipe")
        if recipe_data:
            post_pass = _post_pass(parse_recipe(recipe_data, f"{out.location}/{BUILD_FILE}", base_dir=Path("."),
                                                check_paths=False))
    held = _lock_build(out, None, "merge-manifests")
    try:
        summary = finalize(out, verify=True, post_pass=post_pass)
    finally:
        for lock in held:
            lock.release()
    check_usable(summary, out.location)
    return summary


def format_summary(summary: dict[str, Any]) -> str:
    lines = [f"{summary['name']}: {summary['total_rows']} rows in {len(summary['shards'])} shards"]
    for source, c in summary["per_source"].items():
        lines.append(f"  {source}: {c['rows']} rows from {c['clips_ok']}/{c['clips']} clips")
        for kind in ("skipped", "failed", "rejected_frames"):
            if c.get(kind):
                reasons = ", ".join(f"{r}={n}" for r, n in sorted(c[kind].items()))
                lines.append(f"    {kind.replace('_', ' ')}: {reasons}")
        if c.get("replacement_frames"):
            lines.append(f"    replacement frames: {c['replacement_frames']}")
        if c.get("duplicate_rows"):
            lines.append(f"    near-duplicate rows (duplicate_of set): {c['duplicate_rows']}")
    return "\n".join(lines)
