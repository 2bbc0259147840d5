"""Write manifest shards and the summary. Each shard is complete once its stats file exists."""

from __future__ import annotations

import json
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pyarrow as pa

from .. import __version__
from ..errors import ManifestError
from ..io import sha256_file, write_json_atomic, write_parquet_atomic
from . import schema


def write_shard(
    root: str | Path,
    index: int,
    rows: list[dict[str, Any]],
    errors: list[dict[str, Any]],
    counts: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write one shard's rows, its error rows, then its stats file (the completion marker)."""
    root = Path(root)
    rel_shard = f"{schema.SHARD_DIR}/{schema.shard_name(index)}"
    rel_errors = f"{schema.ERROR_DIR}/{schema.shard_name(index)}"
    write_parquet_atomic(root / rel_shard, pa.Table.from_pylist(rows, schema=schema.ROW_SCHEMA))
    write_parquet_atomic(root / rel_errors, pa.Table.from_pylist(errors, schema=schema.ERROR_SCHEMA))
    stats = {
        "index": index,
        "file": rel_shard,
        "errors_file": rel_errors,
        "rows": len(rows),
        "sha256": sha256_file(root / rel_shard),
        "failed": sum(1 for e in errors if e["status"] == "failed"),
        "counts": counts if counts is not None else count_rows(rows, errors),
    }
    write_json_atomic(root / schema.STATS_DIR / schema.stats_name(index), stats)
    return stats


def count_rows(rows: Iterable[dict[str, Any]], errors: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """Per-source counts: clips_ok, rows, and skipped/failed clips by reason."""
    counts: dict[str, Any] = {}

    def entry(source: str) -> dict[str, Any]:
        return counts.setdefault(source, {"clips_ok": 0, "rows": 0, "skipped": {}, "failed": {}})

    seen: set[tuple[str, str]] = set()
    for row in rows:
        e = entry(row["source"])
        e["rows"] += 1
        if (row["source"], row["clip_id"]) not in seen:
            seen.add((row["source"], row["clip_id"]))
            e["clips_ok"] += 1
    for err in errors:
        bucket = entry(err["source"])[err["status"]]
        bucket[err["reason"]] = bucket.get(err["reason"], 0) + 1
    return counts


def read_shard_stats(root: str | Path, index: int) -> dict[str, Any] | None:
    """The stats of a completed shard, or None if the shard is not complete."""
    path = Path(root) / schema.STATS_DIR / schema.stats_name(index)
    if not path.is_file():
        return None
    try:
        stats = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None  # a torn marker is no marker: the shard is redone
    if not (Path(root) / stats["file"]).is_file():
        return None
    return stats


def merge_counts(into: dict[str, Any], counts: dict[str, Any]) -> None:
    for source, c in counts.items():
        e = into.setdefault(source, {"clips_ok": 0, "rows": 0, "skipped": {}, "failed": {}})
        e["clips_ok"] += c["clips_ok"]
        e["rows"] += c["rows"]
        for kind in ("skipped", "failed"):
            for reason, n in c[kind].items():
                e[kind][reason] = e[kind].get(reason, 0) + n


def finalize(
    root: str | Path,
    num_shards: int,
    info: dict[str, Any],
) -> dict[str, Any]:
    """Check every shard is complete and write manifest.json (last, so its presence = done)."""
    root = Path(root)
    shards, per_source = [], {}
    missing = []
    for i in range(num_shards):
        stats = read_shard_stats(root, i)
        if stats is None:
            missing.append(i)
            continue
        shards.append({k: stats[k] for k in ("index", "file", "errors_file", "rows", "sha256", "failed")})
        merge_counts(per_source, stats["counts"])
    if missing:
        raise ManifestError(f"{root}: shards not complete: {missing[:20]}{' ...' if len(missing) > 20 else ''}")
    for c in per_source.values():
        c["clips"] = c["clips_ok"] + sum(c["skipped"].values()) + sum(c["failed"].values())
    summary = {
        "format_version": schema.FORMAT_VERSION,
        "scr_ft_version": __version__,
        "created_unix": round(time.time(), 3),
        **info,
        "total_rows": sum(s["rows"] for s in shards),
        "total_failed_clips": sum(s["failed"] for s in shards),
        "per_source": per_source,
        "shards": shards,
    }
    write_json_atomic(root / schema.SUMMARY_FILE, summary)
    return summary
