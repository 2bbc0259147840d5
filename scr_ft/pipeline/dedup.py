"""Near duplicates across clips (filters.near_duplicates, scope source | dataset): a pass after the build.

Shards are built independently (worker processes, Ray tasks, SLURM array jobs), so no shard can
know what another holds; a global lock would serialise the build. Instead, once every shard is
complete, one pass reads the `phash` column (8 bytes a row, no image decode) of all shards in
shard order and writes `duplicate_of`: the sample_id of the earliest earlier row, in the same
source (scope source) or anywhere (scope dataset), whose hash is at most `phash_hamming` bits
away. Rows are marked, not dropped; readers skip them with `duplicate_of IS NULL`. Shard order is the build plan's, so the result is the same under every executor, and the
pass runs where the summary is written: at the end of build-dataset, or in merge-manifests.

Lookup: each 64-bit hash is cut into phash_hamming + 1 bit blocks; two hashes within that many
bits agree exactly on at least one block (pigeonhole), so only rows sharing a block are compared.
Only rows kept so far are candidates: a duplicate never becomes the original of another.

A shard is rewritten only when its marks change. Before each rewrite the new file's sha256 goes
into `dedup.json`, so an interrupted pass is no corruption: verification accepts that hash, the
next pass (which gives the same marks) brings the shard's stats up to date and removes the file.
"""

from __future__ import annotations

import hashlib
from typing import Any

import pyarrow as pa

from ..fs import Folder, parquet_bytes
from ..manifest import schema
from ..manifest.writer import PENDING_FILE, pending_hashes


def _blocks(bits: int) -> list[tuple[int, int]]:
    """(shift, mask) of `bits` nearly equal blocks covering 64 bits."""
    out, start = [], 0
    for i in range(bits):
        width = (64 - start) // (bits - i)
        out.append((start, (1 << width) - 1))
        start += width
    return out


def find_near_duplicates(sample_ids: list[str], sources: list[str], hashes: list[int | None], max_bits: int,
                         per_source: bool) -> list[str | None]:
    """duplicate_of of every row, given in order: the earliest kept row within `max_bits` bits, else None."""
    blocks = _blocks(max_bits + 1)
    table: dict[tuple, list[int]] = {}
    out: list[str | None] = [None] * len(sample_ids)
    for i, h in enumerate(hashes):
        if h is None:
            continue
        scope = sources[i] if per_source else ""
        keys = [(scope, b, (h >> shift) & mask) for b, (shift, mask) in enumerate(blocks)]
        match = None
        for key in keys:
            for j in table.get(key, ()):  # ascending: the first hit is this block's earliest
                if match is not None and j >= match:
                    break
                if (hashes[j] ^ h).bit_count() <= max_bits:
                    match = j
                    break
        if match is not None:
            out[i] = sample_ids[match]
            continue
        for key in keys:
            table.setdefault(key, []).append(i)
    return out


def mark_near_duplicates(folder: Folder, all_stats: list[dict[str, Any]], max_bits: int,
                         scope: str) -> list[dict[str, Any]]:
    """Write `duplicate_of` into every shard whose marks change; returns the shards' updated stats."""
    ids, sources, hashes, spans = [], [], [], []
    for stats in all_stats:
        t = folder.read_parquet(stats["file"], ["sample_id", "source", "phash"])
        start = len(ids)
        ids += t.column("sample_id").to_pylist()
        sources += t.column("source").to_pylist()
        hashes += t.column("phash").to_pylist()
        spans.append((start, len(ids)))
    marks = find_near_duplicates(ids, sources, hashes, max_bits, per_source=scope == "source")
    pending = pending_hashes(folder)
    out = []
    for stats, (lo, hi) in zip(all_stats, spans):
        mine = marks[lo:hi]
        table = folder.read_parquet(stats["file"])
        if table.column("duplicate_of").to_pylist() != mine:
            col = table.schema.get_field_index("duplicate_of")
            table = table.set_column(col, table.schema.field(col), pa.array(mine, pa.string()))
            data = parquet_bytes(table.replace_schema_metadata(schema.ROW_SCHEMA.metadata))
            pending[stats["index"]] = hashlib.sha256(data).hexdigest()
            folder.write_json_atomic(PENDING_FILE, {"pending": {str(k): v for k, v in pending.items()}})
            folder.write_bytes_atomic(stats["file"], data)
            stats = {**stats, "sha256": pending[stats["index"]]}
        elif stats["index"] in pending:  # rewritten by an interrupted pass, its stats maybe not
            stats = {**stats, "sha256": folder.sha256(stats["file"])}
        counts = {src: {**c, "duplicate_rows": 0} for src, c in stats["counts"].items()}
        for src, mark in zip(sources[lo:hi], mine):
            if mark is not None:
                counts[src]["duplicate_rows"] += 1
        if counts != stats["counts"] or stats is not all_stats[len(out)]:
            stats = {**stats, "counts": counts}
            folder.write_json_atomic(f"{schema.STATS_DIR}/{schema.stats_name(stats['index'])}", stats)
        out.append(stats)
    folder.delete(PENDING_FILE)
    return out
