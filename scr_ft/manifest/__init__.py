"""Manifest format: schema, reader."""

from .reader import Manifest
from .schema import ERROR_SCHEMA, FORMAT_VERSION, ROW_SCHEMA

__all__ = ["ERROR_SCHEMA", "FORMAT_VERSION", "ROW_SCHEMA", "Manifest"]
