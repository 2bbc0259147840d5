"""Write manifest shards and the summary. Each shard is complete once its stats file exists.

`location` is a local path or a filesystem URI (see `scr_ft.fs.Folder`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable
from typing import Any

import pyarrow as pa

from .. import __version__
from ..errors import ManifestError
from ..fs import Folder
from ..licenses import UNSTATED
from . import schema

BUILD_FILE = "build.json"  # written before any shard: the plan they belong to, and the summary's info
# While the near-duplicate pass rewrites shards: {"pending": {shard index: sha256 of the new file}}
PENDING_FILE = "dedup.json"


def pending_hashes(folder: Folder) -> dict[int, str]:
    """Shard hashes an interrupted near-duplicate pass may have left; verification accepts them."""
    if not folder.is_file(PENDING_FILE):
        return {}
    return {int(k): v for k, v in json.loads(folder.read_text(PENDING_FILE)).get("pending", {}).items()}


def write_shard(
    location: str | Folder,
    index: int,
    rows: list[dict[str, Any]],
    errors: list[dict[str, Any]],
    counts: dict[str, Any] | None = None,
    rejected: list[dict[str, Any]] | None = None,
    filter_counts: dict[str, dict[str, Any]] | None = None,
    attempt: int = 1,
    versions: dict[str, tuple] | None = None,
) -> dict[str, Any]:
    """Write one shard's rows, its error rows, its rejected-frame thumbnails, then its stats file
    (the completion marker). `filter_counts`: per source, `rejected_frames` by filter and
    `replacement_frames` (pipeline/filters.py). `versions`: url -> (size, ETag...) of each remote
    file the shard was built from (fs.recording), kept in its stats."""
    folder = location if isinstance(location, Folder) else Folder(location)
    rel_shard = f"{schema.SHARD_DIR}/{schema.shard_name(index)}"
    rel_errors = f"{schema.ERROR_DIR}/{schema.shard_name(index)}"
    rel_rejected = f"{schema.REJECTED_DIR}/{schema.shard_name(index)}"
    folder.write_parquet_atomic(rel_shard, pa.Table.from_pylist(rows, schema=schema.ROW_SCHEMA))
    folder.write_parquet_atomic(rel_errors, pa.Table.from_pylist(errors, schema=schema.ERROR_SCHEMA))
    folder.write_parquet_atomic(rel_rejected, pa.Table.from_pylist(rejected or [], schema=schema.REJECTED_SCHEMA))
    counts = counts if counts is not None else count_rows(rows, errors)
    for source, fc in (filter_counts or {}).items():
        e = counts.setdefault(source, _empty_counts())
        e["rejected_frames"] = dict(fc.get("rejected_frames", {}))
        e["replacement_frames"] = int(fc.get("replacement_frames", 0))
    stats = {
        "index": index,
        "file": rel_shard,
        "errors_file": rel_errors,
        "rejected_file": rel_rejected,
        "rows": len(rows),
        "sha256": folder.sha256(rel_shard),
        "failed": sum(1 for e in errors if e["status"] == "failed"),
        "counts": counts,
        "attempt": attempt,
    }
    if versions:
        stats["versions"] = {url: list(v) for url, v in sorted(versions.items())}
    folder.write_json_atomic(f"{schema.STATS_DIR}/{schema.stats_name(index)}", stats)
    return stats


def _empty_counts() -> dict[str, Any]:
    return {"clips_ok": 0, "rows": 0, "skipped": {}, "failed": {}, "rejected_frames": {}, "replacement_frames": 0,
            "duplicate_rows": 0, "licenses": {}}


def count_rows(rows: Iterable[dict[str, Any]], errors: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """Per-source counts: clips_ok, rows, skipped/failed clips by reason (filters' counts: zero)."""
    counts: dict[str, Any] = {}

    def entry(source: str) -> dict[str, Any]:
        return counts.setdefault(source, _empty_counts())

    seen: set[tuple[str, str]] = set()
    for row in rows:
        e = entry(row["source"])
        e["rows"] += 1
        lic = row.get("license") or UNSTATED
        e["licenses"][lic] = e["licenses"].get(lic, 0) + 1
        if (row["source"], row["clip_id"]) not in seen:
            seen.add((row["source"], row["clip_id"]))
            e["clips_ok"] += 1
    for err in errors:
        bucket = entry(err["source"])[err["status"]]
        bucket[err["reason"]] = bucket.get(err["reason"], 0) + 1
    return counts


def read_shard_stats(location: str | Folder, index: int) -> dict[str, Any] | None:
    """The stats of a completed shard, or None if the shard is not complete."""
    folder = location if isinstance(location, Folder) else Folder(location)
    rel = f"{schema.STATS_DIR}/{schema.stats_name(index)}"
    if not folder.is_file(rel):
        return None
    try:
        stats = json.loads(folder.read_text(rel))
    except json.JSONDecodeError:
        return None  # a torn marker is no marker: the shard is redone
    if not folder.is_file(stats["file"]):
        return None
    return stats


def merge_counts(into: dict[str, Any], counts: dict[str, Any]) -> None:
    for source, c in counts.items():
        e = into.setdefault(source, _empty_counts())
        for key in ("clips_ok", "rows", "replacement_frames", "duplicate_rows"):
            e[key] += c.get(key, 0)
        for kind in ("skipped", "failed", "rejected_frames", "licenses"):
            for reason, n in c.get(kind, {}).items():
                e[kind][reason] = e[kind].get(reason, 0) + n


def license_counts(per_source: dict[str, Any]) -> dict[str, int]:
    """Rows per licence over every source, most rows first."""
    total: dict[str, int] = {}
    for c in per_source.values():
        for lic, n in c.get("licenses", {}).items():
            total[lic] = total.get(lic, 0) + n
    return dict(sorted(total.items(), key=lambda kv: (-kv[1], kv[0])))


# A pass over the complete shards before the summary is written (the near-duplicate marking of
# pipeline/dedup.py): gets every shard's stats in index order, returns them as they now are.
PostPass = Callable[[Folder, list[dict[str, Any]]], list[dict[str, Any]]]


def finalize(location: str | Folder, num_shards: int | None = None, info: dict[str, Any] | None = None,
             verify: bool = False, post_pass: PostPass | None = None) -> dict[str, Any]:
    """Check every shard of the plan is complete; write manifest.json (last).

    The plan is build.json's, as build-dataset wrote it; code that writes shards itself (tests,
    synthetic data) passes `num_shards` and the summary's `info` instead, which become build.json.
    With `verify`, every shard is re-read: its sha256 and row count must match its stats (what
    `scr-ft merge-manifests` does after shards were built by separate jobs). `post_pass` runs
    after those checks, before the summary. Also writes the folder's dataset card (README.md).
    """
    folder = location if isinstance(location, Folder) else Folder(location)
    if num_shards is not None:
        folder.write_json_atomic(BUILD_FILE, {**(info or {}), "num_shards": num_shards})
    if not folder.is_file(BUILD_FILE):
        raise ManifestError(f"{folder.location}: no {BUILD_FILE}: not a manifest build folder")
    build = json.loads(folder.read_text(BUILD_FILE))
    all_stats, shards, per_source, missing, bad = [], [], {}, [], []
    rewritten = pending_hashes(folder) if verify else {}
    for i in range(build["num_shards"]):
        stats = read_shard_stats(folder, i)
        if stats is None or not folder.is_file(stats["errors_file"]):
            missing.append(i)
            continue
        if verify:
            if folder.sha256(stats["file"]) not in (stats["sha256"], rewritten.get(i)):
                bad.append(f"{stats['file']}: sha256 differs from its stats")
            elif folder.parquet_rows(stats["file"]) != stats["rows"]:
                bad.append(f"{stats['file']}: row count differs from its stats")
        all_stats.append(stats)
    if missing:
        more = " ..." if len(missing) > 20 else ""
        raise ManifestError(f"{folder.location}: {len(missing)} of {build['num_shards']} shards not complete: "
                            f"{missing[:20]}{more} (rerun the build with --resume, or the jobs that own them)")
    if bad:
        raise ManifestError(f"{folder.location}: " + "; ".join(bad))
    if post_pass is not None:
        all_stats = post_pass(folder, all_stats)
    versions: dict[str, list] = {}
    for stats in all_stats:
        keys = ("index", "file", "errors_file", "rejected_file", "rows", "sha256", "failed")
        shards.append({k: stats[k] for k in keys if k in stats})
        merge_counts(per_source, stats["counts"])
        versions.update(stats.get("versions", {}))
    for c in per_source.values():
        c["clips"] = c["clips_ok"] + sum(c["skipped"].values()) + sum(c["failed"].values())
    summary = {
        "format_version": schema.FORMAT_VERSION,
        "scr_ft_version": __version__,
        "created_unix": round(time.time(), 3),
        **build,
        "total_rows": sum(s["rows"] for s in shards),
        "total_failed_clips": sum(s["failed"] for s in shards),
        "total_duplicate_rows": sum(c["duplicate_rows"] for c in per_source.values()),
        "per_source": per_source,
        "licenses": license_counts(per_source),
        "shards": shards,
    }
    if versions:  # the remote files the rows came from, as (size, ETag / generation / modification time)
        summary["source_versions"] = dict(sorted(versions.items()))
    folder.write_bytes_atomic(schema.CARD_FILE, schema.dataset_card(build.get("name", "manifest"),
                                                                   summary["total_rows"]).encode())
    folder.write_json_atomic(schema.SUMMARY_FILE, summary)
    return summary
