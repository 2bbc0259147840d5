"""Fixtures for export tests: an export of the shared 2-step tiny run (tests/conftest.py)."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def exported(tmp_path_factory, trained_run) -> Path:
    from scr_ft.export import export_checkpoint

    out = tmp_path_factory.mktemp("exports") / "scr-ft-v1"
    export_checkpoint(trained_run, out)
    return out
