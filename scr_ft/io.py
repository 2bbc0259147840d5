"""Atomic writes and path safety shared by every stage that writes files."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.fs as pafs
import pyarrow.parquet as pq


def tmp_name(name: str) -> str:
    """Temporary sibling name: host and pid say whose it is (see lock.remove_leftovers)."""
    from .lock import HOST

    return f".{name}.tmp-{HOST}-{os.getpid()}"


def _tmp_path(path: Path) -> Path:
    return path.with_name(tmp_name(path.name))


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write to a temporary sibling, fsync, then rename: readers never see a partial file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    write_bytes_atomic(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


def write_parquet_atomic(path: str | os.PathLike, table: pa.Table, row_group_size: int = 256) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    pq.write_table(table, tmp, row_group_size=row_group_size, compression="zstd")
    os.replace(tmp, path)


def sha256_stream(f, chunk: int = 1 << 20) -> str:
    """sha256 of everything left in a binary file object (local file or pyarrow stream)."""
    h = hashlib.sha256()
    while block := f.read(chunk):
        h.update(block)
    return h.hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    with open(path, "rb") as f:
        return sha256_stream(f)


def resolve_inside(root: str | os.PathLike, relative: str) -> Path:
    """Join `relative` onto `root`, refusing absolute paths and `..` that escape the root."""
    root = Path(root).resolve()
    if os.path.isabs(relative):
        raise ValueError(f"path {relative!r} must be relative to {root}")
    target = (root / relative).resolve()
    if target != root and root not in target.parents:
        raise ValueError(f"path {relative!r} escapes its root {root}")
    return target


class Folder:
    """A folder on any pyarrow / fsspec filesystem: a local path, `file://`, `s3://`, `gs://`,
    `hdfs://`, or an fsspec URI such as `memory://` (through fsspec, if installed).

    Writes go to a temporary sibling and are moved into place. On object stores a move is a copy
    and a delete, not atomic; the build stays correct there because a shard counts as complete
    only once its stats file, written last, exists.
    """

    def __init__(self, location: str | os.PathLike):
        self.location = str(location)
        self.fs, self.root = _filesystem(self.location)
        self.is_local = isinstance(self.fs, pafs.LocalFileSystem)

    def __repr__(self) -> str:
        return f"Folder({self.location!r})"

    def path(self, rel: str = "") -> str:
        """Filesystem path of `rel` (refusing paths that escape the folder)."""
        if not rel:
            return self.root
        if os.path.isabs(rel) or ".." in Path(rel).parts:
            raise ValueError(f"path {rel!r} escapes its root {self.location}")
        return f"{self.root.rstrip('/')}/{rel}"

    def uri(self, rel: str = "") -> str:
        return self.location.rstrip("/") + (f"/{rel}" if rel else "")

    def _info(self, rel: str) -> pafs.FileInfo:
        return self.fs.get_file_info(self.path(rel))

    def exists(self, rel: str = "") -> bool:
        return self._info(rel).type != pafs.FileType.NotFound

    def is_file(self, rel: str) -> bool:
        return self._info(rel).type == pafs.FileType.File

    def is_empty(self) -> bool:
        if not self.exists():
            return True
        return not self.fs.get_file_info(pafs.FileSelector(self.root, recursive=False))

    def list(self, rel: str) -> list[str]:
        """Names of the entries directly under `rel` (empty if it does not exist)."""
        if not self.exists(rel):
            return []
        infos = self.fs.get_file_info(pafs.FileSelector(self.path(rel), recursive=False))
        return sorted(i.base_name for i in infos)

    def read_bytes(self, rel: str) -> bytes:
        with self.fs.open_input_stream(self.path(rel)) as f:
            return f.read()

    def read_text(self, rel: str) -> str:
        return self.read_bytes(rel).decode()

    def mkdir(self, rel: str = "") -> None:
        self.fs.create_dir(self.path(rel), recursive=True)

    def write_bytes_atomic(self, rel: str, data: bytes) -> None:
        if self.is_local:
            write_bytes_atomic(self.path(rel), data)
            return
        final = self.path(rel)
        tmp = f"{final.rsplit('/', 1)[0]}/{tmp_name(final.rsplit('/', 1)[-1])}"
        with self.fs.open_output_stream(tmp) as f:
            f.write(data)
        self.fs.move(tmp, final)

    def write_json_atomic(self, rel: str, obj: Any) -> None:
        self.write_bytes_atomic(rel, (json.dumps(obj, indent=2) + "\n").encode())

    def write_parquet_atomic(self, rel: str, table: pa.Table, row_group_size: int = 256) -> None:
        self.write_bytes_atomic(rel, parquet_bytes(table, row_group_size))

    def read_parquet(self, rel: str, columns: list[str] | None = None) -> pa.Table:
        return pq.read_table(self.path(rel), columns=columns, filesystem=self.fs)

    def parquet_rows(self, rel: str) -> int:
        with self.fs.open_input_file(self.path(rel)) as f:
            return pq.ParquetFile(f).metadata.num_rows

    def sha256(self, rel: str) -> str:
        with self.fs.open_input_stream(self.path(rel)) as f:
            return sha256_stream(f)

    def delete(self, rel: str) -> None:
        if self.is_file(rel):
            self.fs.delete_file(self.path(rel))

    def delete_dir(self, rel: str) -> None:
        if self.exists(rel):
            self.fs.delete_dir(self.path(rel))


def parquet_bytes(table: pa.Table, row_group_size: int = 256) -> bytes:
    """The bytes every manifest Parquet file is written as (zstd)."""
    sink = pa.BufferOutputStream()
    if table.num_rows:
        pq.write_table(table, sink, row_group_size=row_group_size, compression="zstd")
    else:  # no row group at all: readers that size batches by the first row group (datasets) skip it
        pq.ParquetWriter(sink, table.schema, compression="zstd").close()
    return sink.getvalue().to_pybytes()


def _filesystem(location: str) -> tuple[pafs.FileSystem, str]:
    if "://" not in location:
        return pafs.LocalFileSystem(), str(Path(location).absolute())
    try:
        return pafs.FileSystem.from_uri(location)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, ValueError):
        pass
    try:
        import fsspec
    except ImportError as e:
        raise ValueError(f"{location}: pyarrow does not know this filesystem and fsspec is not installed") from e
    fs, path = fsspec.core.url_to_fs(location)
    return pafs.PyFileSystem(pafs.FSSpecHandler(fs)), path
