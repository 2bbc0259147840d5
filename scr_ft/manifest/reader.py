"""Read a built manifest folder (see schema.py for the layout); local path or filesystem URI."""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow as pa

from ..errors import ManifestError
from ..fs import Folder, PathEscape, inside, sealed_problems
from ..licenses import UNSTATED
from . import schema


class Manifest:
    """Read-only view of a manifest folder. Build one with `scr-ft build-dataset`."""

    def __init__(self, root: str | Path):
        self.folder = Folder(root)
        self.root = Path(self.folder.root) if self.folder.is_local else str(root)
        where = self.folder.location
        if not self.folder.is_file(schema.SUMMARY_FILE):
            hint = " (the build has not finished: rerun it with --resume)" if self.folder.exists(schema.STATS_DIR) else ""
            raise ManifestError(f"{where}: no {schema.SUMMARY_FILE}, not a complete manifest{hint}")
        try:
            self.summary: dict[str, Any] = json.loads(self.folder.read_text(schema.SUMMARY_FILE))
        except json.JSONDecodeError as e:
            raise ManifestError(f"{where}/{schema.SUMMARY_FILE}: not valid JSON ({e})") from e
        version = self.summary.get("format_version")
        if version not in schema.READABLE_VERSIONS:
            raise ManifestError(f"{where}/{schema.SUMMARY_FILE}: format_version {version!r}, "
                                f"this scr-ft reads {', '.join(map(str, schema.READABLE_VERSIONS))}")
        self.format_version: int = version
        try:
            self._shards = [s["file"] for s in self.summary["shards"]]
            self._errors = [s["errors_file"] for s in self.summary["shards"]]
            self._rejected = [s["rejected_file"] for s in self.summary["shards"] if s.get("rejected_file")]
        except (KeyError, TypeError) as e:
            raise ManifestError(f"{where}/{schema.SUMMARY_FILE}: malformed shard list ({e})") from e
        try:
            for rel in self._shards + self._errors + self._rejected:
                self.folder.path(rel)  # refuses paths (and, local, links) that lead out of the manifest
            # Local manifests expose plain paths (what file-based readers such as the trainer open).
            self.shard_paths = ([Path(inside(self.root, rel, real=True)) for rel in self._shards] if self.folder.is_local
                                else [self.folder.uri(rel) for rel in self._shards])
        except PathEscape as e:
            raise ManifestError(f"{where}/{schema.SUMMARY_FILE}: {e} (a file listed there must be inside the "
                                "manifest, not a link out of it)") from e
        except TypeError as e:
            raise ManifestError(f"{where}/{schema.SUMMARY_FILE}: malformed shard list ({e})") from e

    @property
    def num_rows(self) -> int:
        return int(self.summary["total_rows"])

    def __len__(self) -> int:
        return self.num_rows

    def read_shard(self, i: int, columns: list[str] | None = None) -> pa.Table:
        """One shard's rows; an older shard gets the columns of later versions as nulls."""
        rel = self._shards[i]
        absent = schema.missing_columns(self.format_version)
        old = bool(absent)
        file_columns = [c for c in columns if c not in absent] if (old and columns) else columns
        try:
            table = self.folder.read_parquet(rel, file_columns)
        except (OSError, pa.ArrowException) as e:
            raise ManifestError(f"{self.folder.uri(rel)}: cannot read shard ({e})") from e
        if old:
            table = schema.upgrade_table(table)
            table = table.select(columns) if columns else table
        missing = set(columns or schema.ROW_SCHEMA.names) - set(table.column_names)
        if missing:
            raise ManifestError(f"{self.folder.uri(rel)}: missing columns {sorted(missing)}")
        return table

    def table(self, columns: list[str] | None = None) -> pa.Table:
        tables = [self.read_shard(i, columns) for i in range(len(self._shards))]
        if not tables:
            return schema.ROW_SCHEMA.empty_table().select(columns or schema.ROW_SCHEMA.names)
        try:
            return pa.concat_tables(tables)
        except pa.ArrowInvalid as e:
            first = tables[0].schema
            for rel, t in zip(self._shards, tables):
                if not t.schema.equals(first):
                    diff = sorted({f"{f.name}: {f.type}" for f in t.schema} ^ {f"{f.name}: {f.type}" for f in first})
                    raise ManifestError(f"{self.folder.uri(rel)}: its schema differs from {self._shards[0]}'s "
                                        f"({'; '.join(diff[:6])}); rebuild it or the manifest") from e
            raise ManifestError(f"{self.folder.location}: shards cannot be read together ({e})") from e

    def license_rows(self) -> dict[str, int]:
        """Rows per licence, most first: manifest.json's count (format 3), else counted from the
        shards (an older manifest has no `license` column: every row is `unstated`)."""
        counts = self.summary.get("licenses")
        if counts is None:
            values = self.table(["license"]).column("license").to_pylist()
            counts = dict(Counter(v or UNSTATED for v in values).most_common())
        return counts

    def rows(self, columns: list[str] | None = None) -> Iterator[dict[str, Any]]:
        for i in range(len(self._shards)):
            yield from self.read_shard(i, columns).to_pylist()

    def rejected(self) -> pa.Table:
        """Thumbnails of the frames the recipe's filters rejected (a few per shard and filter)."""
        tables = [self.folder.read_parquet(rel) for rel in self._rejected]
        return pa.concat_tables(tables) if tables else schema.REJECTED_SCHEMA.empty_table()

    def hf_features(self):
        """`datasets.Features` for `datasets.load_dataset("parquet", ..., features=...)` (image: datasets.Image)."""
        return schema.hf_features()

    def errors(self) -> pa.Table:
        tables = [self.folder.read_parquet(rel) for rel in self._errors]
        return pa.concat_tables(tables) if tables else schema.ERROR_SCHEMA.empty_table()

    def verify(self) -> list[str]:
        """Check every shard's sha256 and row count against the summary; returns the problems."""
        problems = []
        for entry, rel in zip(self.summary["shards"], self._shards):
            found = sealed_problems(self.folder.root, {rel: {"sha256": entry["sha256"]}}, schema.SUMMARY_FILE,
                                    name=self.folder.uri)
            if not found and self.folder.parquet_rows(rel) != entry["rows"]:
                found = [f"{self.folder.uri(rel)}: row count differs from {schema.SUMMARY_FILE}"]
            problems += found
        return problems
