"""Export: a training checkpoint -> a diffusers SD folder other tools load (see export.py).

`export.py` needs torch; it is imported on first use so `scr-ft --help` (which registers this
package's CLI) does not load it.
"""

from ..checksums import CHECKSUM_FILE, verify_checksums, write_checksums

__all__ = ["CHECKSUM_FILE", "ExportError", "ExportResult", "export_checkpoint", "resolve_checkpoint",
           "verify_checksums", "write_checksums"]

_LAZY = {"ExportError", "ExportResult", "export_checkpoint", "resolve_checkpoint"}


def __getattr__(name: str):
    if name in _LAZY:
        from . import export

        return getattr(export, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
