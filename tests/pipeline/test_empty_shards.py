"""A shard whose every clip failed is a legitimate part of a manifest (0 rows): a real dataset with a
bad stretch of videos has many. Every consumer reads such a manifest: inspect, verify, filters,
sliced builds + merge, pyarrow / DuckDB / Hugging Face readers, and training (cached and uncached)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from scr_ft.config import load_recipe
from scr_ft.executors import LocalExecutor
from scr_ft.manifest import Manifest
from scr_ft.pipeline import build_dataset
from scr_ft.pipeline.build import merge_manifests
from tests.conftest import cli, write_recipe

ROWS = 16  # the 4 EPIC clips whose media is present, 4 frames each


def _recipe(data: Path, tmp: Path, **top) -> Path:
    # clips_per_shard 2: the first two shards hold only P01's clips, whose video is removed below
    return write_recipe(tmp / "r.yaml", {
        "name": "empty-shards", "seed": 0, "clips_per_shard": 2, **top,
        "sources": [{"kind": "epic_kitchens_100", "annotations": str(data / "EPIC_100_train.csv"),
                     "media": str(data / "EPIC-KITCHENS")}]})


@pytest.fixture(scope="module")
def lost_videos(sample_root, tmp_path_factory) -> Path:
    """Sample data whose P01 videos are gone, the way a partly downloaded EPIC-KITCHENS is."""
    data = tmp_path_factory.mktemp("lost") / "data"
    shutil.copytree(sample_root, data)
    for video in (data / "EPIC-KITCHENS" / "P01" / "videos").iterdir():
        video.unlink()
    return data


@pytest.fixture(scope="module")
def manifest(lost_videos, tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("empty")
    build_dataset(load_recipe(_recipe(lost_videos, tmp)), tmp / "m", workers=0, progress=False)
    return tmp / "m"


def _shard_rows(folder: Path) -> list[int]:
    return [s["rows"] for s in json.loads((folder / "manifest.json").read_text())["shards"]]


def test_the_build_writes_empty_shards_and_reads_them(manifest):
    rows = _shard_rows(manifest)
    assert 0 in rows and sum(rows) == ROWS, rows
    m = Manifest(manifest)
    assert m.verify() == []
    empty = rows.index(0)
    assert m.read_shard(empty).num_rows == 0 and m.table().num_rows == ROWS
    assert len(list(m.rows(["caption"]))) == ROWS
    assert pq.read_table(m.shard_paths[empty]).schema.names == m.read_shard(0).schema.names


def test_inspect_reads_a_manifest_with_empty_shards(manifest, tmp_path, capsys):
    assert cli(["inspect", manifest, "--out", tmp_path / "inspect", "--verify"]) == 0
    out = capsys.readouterr().out
    assert f"{ROWS} rows" in out and (tmp_path / "inspect" / "contact_sheet.png").is_file()


def test_filters_run_over_empty_shards(lost_videos, tmp_path):
    filters = {"blur": {"min_laplacian_var": 0.0}, "exposure": {"min_mean": 0, "max_mean": 255},
               "near_duplicates": {"scope": "dataset", "phash_hamming": 0}, "caption": {"min_words": 1}}
    build_dataset(load_recipe(_recipe(lost_videos, tmp_path, filters=filters)), tmp_path / "m", workers=0,
                  progress=False)
    rows = _shard_rows(tmp_path / "m")
    assert 0 in rows and 0 < sum(rows) <= ROWS
    assert Manifest(tmp_path / "m").verify() == []


def test_sliced_build_with_an_empty_slice_merges(lost_videos, tmp_path):
    recipe = load_recipe(_recipe(lost_videos, tmp_path))
    out = tmp_path / "m"
    for index in range(2):  # slice 0 holds only empty shards
        build_dataset(recipe, out, LocalExecutor(0, job_index=index, num_jobs=2), progress=False)
    summary = merge_manifests(out)
    assert summary["total_rows"] == ROWS and 0 in _shard_rows(out)
    assert Manifest(out).verify() == []


def test_duckdb_and_hugging_face_read_empty_shards(manifest, tmp_path, monkeypatch):
    duckdb = pytest.importorskip("duckdb")
    assert duckdb.sql(f"SELECT count(*) FROM '{manifest}/shards/*.parquet'").fetchall() == [(ROWS,)]
    datasets = pytest.importorskip("datasets")
    monkeypatch.setattr(datasets.config, "HF_HUB_OFFLINE", True, raising=False)
    monkeypatch.setattr(datasets.config, "HF_DATASETS_OFFLINE", True, raising=False)
    ds = datasets.load_dataset(str(manifest), split="train", cache_dir=str(tmp_path / "cache"))
    assert len(ds) == ROWS


@pytest.mark.parametrize("cached", [True, False], ids=["latent-cache", "images"])
def test_training_on_a_manifest_with_empty_shards(manifest, tiny_model, tmp_path, cached):
    from scr_ft.train.config import TrainConfig
    from scr_ft.train.launch import run_train

    cfg = TrainConfig(data=str(manifest), pretrained=str(tiny_model), output_dir=str(tmp_path / "run"), cpu=True,
                      gpus=1, batch_size=4, resolution=64, allow_resize=True, num_workers=0, report_to="none",
                      max_steps=1,
                      cache_latents=cached, cache_dir=str(tmp_path / "cache") if cached else None)
    assert run_train(cfg) == 0
    assert (tmp_path / "run" / "checkpoint-1" / "COMPLETE.json").is_file()
    if cached:
        from safetensors import safe_open

        empty = _shard_rows(manifest).index(0)
        with safe_open(str(tmp_path / "cache" / f"shard-{empty:05d}.safetensors"), "pt") as f:
            assert f.get_slice("mean").get_shape()[0] == 0
            assert f.get_slice("mean").get_shape()[1:] == [4, 8, 8]
