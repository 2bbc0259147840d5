"""A manifest opens as it is with the readers people already use; version-1 manifests still read."""

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from scr_ft.config import load_recipe
from scr_ft.manifest import Manifest
from scr_ft.pipeline import build_dataset
from tests.conftest import demo_recipe_dict, write_recipe

V1_FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "manifest_v1"  # built by scr-ft 0.1.0 (format 1)
COUNTS = {"epic_kitchens_100": 32, "ssv2": 16, "bridge_v2": 12}


@pytest.fixture(scope="module")
def manifest(sample_root, tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("interop")
    build_dataset(load_recipe(write_recipe(tmp / "r.yaml", demo_recipe_dict(sample_root))), tmp / "m", workers=0,
                  progress=False)
    return tmp / "m"


def test_pyarrow_dataset(manifest):
    import pyarrow.compute as pc
    import pyarrow.dataset as ds

    table = ds.dataset(manifest / "shards", format="parquet").to_table(columns=["source", "phash"])
    counts = table.group_by("source").aggregate([("phash", "count")]).to_pylist()
    assert {r["source"]: r["phash_count"] for r in counts} == COUNTS
    assert table.schema.field("phash").type == pa.uint64()
    assert pc.min(table.column("phash")).as_py() > 0


def test_duckdb(manifest):
    duckdb = pytest.importorskip("duckdb")
    rows = duckdb.sql(f"SELECT source, count(*) FROM '{manifest}/shards/*.parquet' GROUP BY 1").fetchall()
    assert dict(rows) == COUNTS
    # later filtering from the stored columns, no decode: near pairs by Hamming distance of the hashes
    shards = f"'{manifest}/shards/*.parquet'"
    near = duckdb.sql(f"SELECT count(*) FROM {shards} a, {shards} b WHERE a.sample_id < b.sample_id "
                      "AND bit_count(xor(a.phash, b.phash)) <= 6").fetchall()[0][0]
    hashes = [r["phash"] for r in Manifest(manifest).rows(["phash"])]
    want = sum((a ^ b).bit_count() <= 6 for i, a in enumerate(hashes) for b in hashes[i + 1:])
    assert near == want > 0


def test_pandas(manifest):
    pd = pytest.importorskip("pandas")
    df = pd.read_parquet(manifest / "shards")
    assert df.groupby("source").size().to_dict() == COUNTS
    assert isinstance(df["image"].iloc[0], bytes) and df["image"].iloc[0][:2] == b"\xff\xd8"
    assert df["duplicate_of"].isna().all() and df["laplacian_var"].gt(0).all()


def _offline(monkeypatch):
    datasets = pytest.importorskip("datasets")
    monkeypatch.setattr(datasets.config, "HF_HUB_OFFLINE", True, raising=False)
    monkeypatch.setattr(datasets.config, "HF_DATASETS_OFFLINE", True, raising=False)
    return datasets


def test_hugging_face_datasets_parquet_decodes_images(manifest, tmp_path, monkeypatch):
    datasets = _offline(monkeypatch)
    ds = datasets.load_dataset("parquet", data_files=f"{manifest}/shards/*.parquet", split="train",
                               features=Manifest(manifest).hf_features(), cache_dir=str(tmp_path / "cache"))
    assert len(ds) == 60 and isinstance(ds.features["image"], datasets.Image)
    img = ds[0]["image"]
    assert img.size == (256, 256) and np.asarray(img).shape == (256, 256, 3)
    assert ds[0]["caption"].startswith("Human hand ") and isinstance(ds[0]["phash"], int)


def test_hugging_face_datasets_folder_reads_the_dataset_card(manifest, tmp_path, monkeypatch):
    datasets = _offline(monkeypatch)
    ds = datasets.load_dataset(str(manifest), split="train", cache_dir=str(tmp_path / "cache"))
    assert len(ds) == 60 and isinstance(ds.features["image"], datasets.Image)
    assert ds.features["phash"].dtype == "uint64"
    assert sorted(ds.features) == sorted(Manifest(manifest).hf_features())


def test_version_1_manifest_still_reads(tmp_path):
    m = Manifest(V1_FIXTURE)
    assert m.format_version == 1 and m.verify() == []
    rows = list(m.rows())
    assert len(rows) == m.num_rows == 6
    assert all(r["phash"] is None and r["duplicate_of"] is None for r in rows)
    assert rows[0]["image"][:2] == b"\xff\xd8" and rows[0]["caption"].startswith("Human hand ")
    table = m.table(["sample_id", "phash", "laplacian_var"])
    assert table.column_names == ["sample_id", "phash", "laplacian_var"] and table.column("phash").null_count == 6
    assert m.rejected().num_rows == 0
    from scr_ft.inspect import inspect_manifest

    report = inspect_manifest(V1_FIXTURE, out_dir=tmp_path, rejected=True)
    assert "format v1" in report.text and not report.problems
