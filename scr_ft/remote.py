"""Old import path of the remote readers; they live in `scr_ft.fs`, the one filesystem layer.
Kept so code written against `scr_ft.remote` keeps working; new code imports `scr_ft.fs`."""

from .fs import (  # noqa: F401
    CACHE_ENV,
    CACHE_SIZE_ENV,
    RETRIES_ENV,
    MediaCache,
    RangeFile,
    RemoteReadError,
    cache_root,
    download,
    exists,
    filesystem,
    forget_filesystems,
    is_dir,
    is_file,
    is_remote,
    join,
    listdir,
    local_copy,
    local_path,
    media_cache,
    open_input,
    read_bytes,
    walk,
)
