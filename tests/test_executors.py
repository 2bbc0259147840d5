"""Same pipeline, interchangeable executors: local, Ray, SLURM-array slices; any filesystem."""

import json

import pytest

from scr_ft.config import load_recipe
from scr_ft.errors import ManifestError
from scr_ft.manifest import Manifest
from scr_ft.pipeline import build_dataset, merge_manifests
from tests.conftest import cli, demo_recipe_dict, write_recipe


def _recipe(root, tmp):
    return load_recipe(write_recipe(tmp / "recipe.yaml", demo_recipe_dict(root, clips_per_shard=2)))


def _shards(summary):
    return [(s["file"], s["rows"], s["sha256"]) for s in summary["shards"]]


@pytest.fixture(scope="module")
def reference(sample_root, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ref")
    return _shards(build_dataset(_recipe(sample_root, tmp), tmp / "m", workers=2, progress=False))


@pytest.mark.slow
def test_ray_executor_gives_the_local_shards(sample_root, tmp_path, reference):
    pytest.importorskip("ray", reason="the Ray executor needs the ray extra: pip install 'scr-ft[ray]'")
    summary = build_dataset(_recipe(sample_root, tmp_path), tmp_path / "m", workers=2, executor="ray",
                            progress=False)
    assert _shards(summary) == reference


def test_slurm_array_slices_then_merge_give_the_local_shards(sample_root, tmp_path, reference, monkeypatch, capsys):
    recipe = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root, clips_per_shard=2))
    out = tmp_path / "m"
    for task_id in (11, 10):  # array tasks 10-12, run out of order
        monkeypatch.setenv("SLURM_ARRAY_TASK_ID", str(task_id))
        monkeypatch.setenv("SLURM_ARRAY_TASK_MIN", "10")
        monkeypatch.setenv("SLURM_ARRAY_TASK_COUNT", "3")
        assert cli(["build-dataset", str(recipe), "--out", str(out), "--executor", "slurm", "--quiet"]) == 0
    assert not (out / "manifest.json").exists()
    built = sorted(p.name for p in (out / "stats").iterdir())
    assert built == [f"shard-{i:05d}.json" for i in range(8) if i % 3 in (0, 1)]
    with pytest.raises(ManifestError, match=r"2 of 8 shards not complete: \[2, 5\]"):
        merge_manifests(out)
    assert cli(["build-dataset", str(recipe), "--out", str(out), "--shard-index", "2", "--num-shards", "3",
                 "--quiet"]) == 0
    assert cli(["merge-manifests", str(out)]) == 0
    assert _shards(Manifest(out).summary) == reference
    # a shard changed after its job finished is caught by the merge
    (out / "manifest.json").unlink()
    shard = out / "shards" / "shard-00004.parquet"
    shard.write_bytes(shard.read_bytes()[:-1] + b"\1")
    with pytest.raises(ManifestError, match="shard-00004.parquet: sha256 differs"):
        merge_manifests(out)


def test_output_on_a_filesystem_uri(sample_root, tmp_path, reference):
    uri = (tmp_path / "m").as_uri()  # file:///...
    summary = build_dataset(_recipe(sample_root, tmp_path), uri, workers=2, progress=False)
    assert _shards(summary) == reference
    assert Manifest(uri).num_rows == Manifest(tmp_path / "m").num_rows == 60
    assert Manifest(uri).verify() == []


def test_output_on_an_fsspec_filesystem(sample_root, tmp_path, reference):
    pytest.importorskip("fsspec")
    uri = "memory://scr-ft-test/m"  # process-local: inline workers only
    summary = build_dataset(_recipe(sample_root, tmp_path), uri, workers=0, progress=False)
    assert _shards(summary) == reference
    manifest = Manifest(uri)
    assert manifest.verify() == [] and manifest.errors().num_rows == 1
    rows = list(manifest.rows(["sample_id", "caption"]))
    assert len(rows) == 60 and rows[0]["caption"].startswith("Human hand ")
    summary_json = json.loads(manifest.folder.read_text("manifest.json"))
    assert summary_json["num_shards"] == 8


def test_bad_slice_flags(sample_root, tmp_path, capsys):
    recipe = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root))
    assert cli(["build-dataset", str(recipe), "--out", str(tmp_path / "m"), "--shard-index", "3",
                 "--num-shards", "3"]) == 2
    assert cli(["build-dataset", str(recipe), "--out", str(tmp_path / "m"), "--executor", "slurm"]) == 2
    assert "SLURM_ARRAY_TASK_ID" in capsys.readouterr().err
