"""Shared fixtures: sample data in the real layouts (generated once per session) and recipes."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml

from scr_ft.sample_data import make_sample_data


@pytest.fixture(scope="session")
def sample_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sample_data")
    make_sample_data(root)
    return root


@pytest.fixture
def sample_copy(sample_root, tmp_path) -> Path:
    """A private copy of the sample data that a test may damage."""
    dst = tmp_path / "data"
    shutil.copytree(sample_root, dst)
    return dst


def demo_recipe_dict(root: Path, **top) -> dict:
    return {
        "name": "test",
        "seed": 0,
        "clips_per_shard": 3,
        **top,
        "sources": [
            {"kind": "epic_kitchens_100", "annotations": str(root / "EPIC_100_train.csv"),
             "media": str(root / "EPIC-KITCHENS")},
            {"kind": "ssv2", "annotations": str(root / "labels" / "train.json"),
             "media": str(root / "20bn-something-something-v2")},
            {"kind": "bridge_v2", "media": str(root / "bridge" / "raw")},
        ],
    }


def write_recipe(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path
