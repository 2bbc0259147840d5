"""Read a built manifest folder (see schema.py for the layout)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import ManifestError
from ..io import resolve_inside, sha256_file
from . import schema


class Manifest:
    """Read-only view of a manifest folder. Build one with `scr-ft build-dataset`."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        summary_path = self.root / schema.SUMMARY_FILE
        if not summary_path.is_file():
            hint = " (the build has not finished: rerun it with --resume)" if (self.root / schema.STATS_DIR).is_dir() else ""
            raise ManifestError(f"{self.root}: no {schema.SUMMARY_FILE}, not a complete manifest{hint}")
        try:
            self.summary: dict[str, Any] = json.loads(summary_path.read_text())
        except json.JSONDecodeError as e:
            raise ManifestError(f"{summary_path}: not valid JSON ({e})") from e
        version = self.summary.get("format_version")
        if version != schema.FORMAT_VERSION:
            raise ManifestError(
                f"{summary_path}: format_version {version!r}, this scr-ft reads {schema.FORMAT_VERSION}"
            )
        try:
            self.shard_paths = [resolve_inside(self.root, s["file"]) for s in self.summary["shards"]]
            self.error_paths = [resolve_inside(self.root, s["errors_file"]) for s in self.summary["shards"]]
        except (KeyError, TypeError) as e:
            raise ManifestError(f"{summary_path}: malformed shard list ({e})") from e
        except ValueError as e:
            raise ManifestError(f"{summary_path}: {e}") from e

    @property
    def num_rows(self) -> int:
        return int(self.summary["total_rows"])

    def __len__(self) -> int:
        return self.num_rows

    def read_shard(self, i: int, columns: list[str] | None = None) -> pa.Table:
        path = self.shard_paths[i]
        try:
            table = pq.read_table(path, columns=columns)
        except (OSError, pa.ArrowException) as e:
            raise ManifestError(f"{path}: cannot read shard ({e})") from e
        missing = set(columns or schema.ROW_SCHEMA.names) - set(table.column_names)
        if missing:
            raise ManifestError(f"{path}: missing columns {sorted(missing)}")
        return table

    def table(self, columns: list[str] | None = None) -> pa.Table:
        tables = [self.read_shard(i, columns) for i in range(len(self.shard_paths))]
        if not tables:
            names = columns or schema.ROW_SCHEMA.names
            return schema.ROW_SCHEMA.empty_table().select(names)
        return pa.concat_tables(tables)

    def rows(self, columns: list[str] | None = None) -> Iterator[dict[str, Any]]:
        for i in range(len(self.shard_paths)):
            yield from self.read_shard(i, columns).to_pylist()

    def errors(self) -> pa.Table:
        tables = [pq.read_table(p) for p in self.error_paths]
        return pa.concat_tables(tables) if tables else schema.ERROR_SCHEMA.empty_table()

    def verify(self) -> list[str]:
        """Check every shard's sha256 and row count against the summary; returns the problems."""
        problems = []
        for entry, path in zip(self.summary["shards"], self.shard_paths):
            if not path.is_file():
                problems.append(f"{path}: missing")
                continue
            if sha256_file(path) != entry["sha256"]:
                problems.append(f"{path}: sha256 differs from {schema.SUMMARY_FILE}")
            elif pq.ParquetFile(path).metadata.num_rows != entry["rows"]:
                problems.append(f"{path}: row count differs from {schema.SUMMARY_FILE}")
        return problems
