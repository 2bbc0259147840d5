"""Export: a training checkpoint -> a diffusers SD folder other tools load (see export.py)."""

from .checksums import CHECKSUM_FILE, verify_checksums, write_checksums
from .export import ExportError, ExportResult, export_checkpoint, resolve_checkpoint

__all__ = ["CHECKSUM_FILE", "ExportError", "ExportResult", "export_checkpoint", "resolve_checkpoint",
           "verify_checksums", "write_checksums"]
