"""Old import path of the atomic writers and hashes; they live in `scr_ft.fs`, the one filesystem
layer. Kept so code written against `scr_ft.io` keeps working; new code imports `scr_ft.fs`."""

from .fs import (  # noqa: F401
    Folder,
    parquet_bytes,
    sha256_file,
    sha256_stream,
    tmp_name,
    write_bytes_atomic,
    write_json_atomic,
    write_parquet_atomic,
)
