"""Near duplicates across clips (scope source / dataset): the pass after the build, under every executor."""

import random

import pytest

from scr_ft.config import load_recipe
from scr_ft.executors import RayExecutor
from scr_ft.manifest import Manifest
from scr_ft.pipeline import build_dataset, merge_manifests
from scr_ft.pipeline.dedup import find_near_duplicates
from tests.conftest import cli, demo_recipe_dict, write_recipe

BITS = 6  # on the sample clips: some frames of different clips are this close, none of different content


def _recipe_dict(root, scope="dataset"):
    return demo_recipe_dict(root, clips_per_shard=2, filters={"near_duplicates": {"phash_hamming": BITS,
                                                                                 "scope": scope}})


def _marks(path) -> list[tuple[str, str | None]]:
    return [(r["sample_id"], r["duplicate_of"]) for r in Manifest(path).rows(["sample_id", "duplicate_of"])]


def _brute_force(rows, bits, per_source):
    kept, out = [], []
    for r in rows:
        match = next((k for k in kept if (not per_source or k["source"] == r["source"])
                      and (k["phash"] ^ r["phash"]).bit_count() <= bits), None)
        out.append(match["sample_id"] if match else None)
        if match is None:
            kept.append(r)
    return out


def test_block_lookup_finds_what_comparing_every_pair_finds():
    rng = random.Random(0)
    base = [rng.getrandbits(64) for _ in range(60)]
    hashes = []
    for _ in range(400):  # many near copies of a few hashes, some exact, some far
        h = rng.choice(base)
        for _ in range(rng.choice([0, 1, 3, 5, 8, 20])):
            h ^= 1 << rng.randrange(64)
        hashes.append(h)
    rows = [{"sample_id": f"s{i}", "source": "ab"[i % 2], "phash": h} for i, h in enumerate(hashes)]
    for bits in (0, 4, 6):
        for per_source in (False, True):
            got = find_near_duplicates([r["sample_id"] for r in rows], [r["source"] for r in rows], hashes, bits,
                                       per_source)
            assert got == _brute_force(rows, bits, per_source)
            assert any(got)
    # rows without a hash (synthetic rows, version-1 shards) are never matched
    assert find_near_duplicates(["a", "b"], ["x", "x"], [None, None], 4, False) == [None, None]


@pytest.fixture(scope="module")
def reference(sample_root, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("dedup")
    recipe = load_recipe(write_recipe(tmp / "r.yaml", _recipe_dict(sample_root)))
    summary = build_dataset(recipe, tmp / "m", workers=2, progress=False)
    return summary, _marks(tmp / "m"), tmp / "m"


def test_dataset_scope_marks_the_earliest_close_row(sample_root, tmp_path, reference):
    summary, marks, path = reference
    rows = list(Manifest(path).rows(["sample_id", "source", "phash", "duplicate_of"]))
    assert [r["duplicate_of"] for r in rows] == _brute_force(rows, BITS, per_source=False)
    duplicates = sum(m is not None for _, m in marks)
    assert duplicates > 0 and summary["total_duplicate_rows"] == duplicates
    assert sum(c["duplicate_rows"] for c in summary["per_source"].values()) == duplicates
    assert summary["total_rows"] == 60  # marked, not dropped
    assert Manifest(path).verify() == []  # rewritten shards carry their new sha256
    # some duplicates cross sources; scope source keeps those
    by_id = {r["sample_id"]: r["source"] for r in rows}
    assert any(by_id[s] != by_id[m] for s, m in marks if m)
    src = build_dataset(load_recipe(write_recipe(tmp_path / "r.yaml", _recipe_dict(sample_root, "source"))),
                        tmp_path / "s", workers=0, progress=False)
    src_marks = _marks(tmp_path / "s")
    assert all(by_id[s] == by_id[m] for s, m in src_marks if m)
    assert 0 < src["total_duplicate_rows"] < duplicates


@pytest.mark.slow
def test_ray_gives_the_same_marks(sample_root, tmp_path, reference):
    pytest.importorskip("ray", reason="the Ray executor needs the ray extra: pip install 'scr-ft[ray]'")
    summary, marks, _ = reference
    recipe = load_recipe(write_recipe(tmp_path / "r.yaml", _recipe_dict(sample_root)))
    ray_summary = build_dataset(recipe, tmp_path / "m", RayExecutor(workers=2), progress=False)
    assert _marks(tmp_path / "m") == marks
    assert [s["sha256"] for s in ray_summary["shards"]] == [s["sha256"] for s in summary["shards"]]


def test_slurm_slices_then_merge_give_the_same_marks(sample_root, tmp_path, reference, monkeypatch):
    summary, marks, _ = reference
    recipe = write_recipe(tmp_path / "r.yaml", _recipe_dict(sample_root))
    out = tmp_path / "m"
    for task_id in (2, 0, 1):
        monkeypatch.setenv("SLURM_ARRAY_TASK_ID", str(task_id))
        monkeypatch.setenv("SLURM_ARRAY_TASK_MIN", "0")
        monkeypatch.setenv("SLURM_ARRAY_TASK_COUNT", "3")
        assert cli(["build-dataset", str(recipe), "--out", str(out), "--executor", "slurm", "--quiet"]) == 0
    # before the merge no slice knows the others: nothing is marked yet
    assert all(m is None for _, m in _marks_of_shards(out))
    assert cli(["merge-manifests", str(out)]) == 0
    assert _marks(out) == marks
    assert [s["sha256"] for s in Manifest(out).summary["shards"]] == [s["sha256"] for s in summary["shards"]]
    again = merge_manifests(out)  # idempotent: a second merge rewrites nothing
    assert [s["sha256"] for s in again["shards"]] == [s["sha256"] for s in summary["shards"]]


def _marks_of_shards(out):
    import pyarrow.parquet as pq

    return [(r["sample_id"], r["duplicate_of"]) for f in sorted((out / "shards").glob("*.parquet"))
            for r in pq.read_table(f, columns=["sample_id", "duplicate_of"]).to_pylist()]


def test_inspect_draws_duplicates_beside_their_originals(reference, tmp_path, capsys):
    _, _, path = reference
    assert cli(["inspect", str(path), "--rejected", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "near-duplicate rows" in out and (tmp_path / "rejected.png").is_file()


def test_an_interrupted_pass_is_finished_by_the_next_merge(reference, tmp_path):
    import json
    import shutil

    summary, marks, path = reference
    out = tmp_path / "m"
    shutil.copytree(path, out)
    # the state a kill leaves between rewriting a shard and its stats: stats hold the old hash
    index = next(s["index"] for s in summary["shards"] if s["rows"])
    stats_file = out / "stats" / f"shard-{index:05d}.json"
    stats = json.loads(stats_file.read_text())
    new_sha, stats["sha256"] = stats["sha256"], "0" * 64
    stats_file.write_text(json.dumps(stats))
    (out / "dedup.json").write_text(json.dumps({"pending": {str(index): new_sha}}))
    (out / "manifest.json").unlink()
    merged = merge_manifests(out)
    assert [s["sha256"] for s in merged["shards"]] == [s["sha256"] for s in summary["shards"]]
    assert not (out / "dedup.json").exists() and Manifest(out).verify() == [] and _marks(out) == marks


def test_training_reads_every_row_but_the_marked_duplicates_once_per_epoch(reference):
    import hashlib

    import torch

    from scr_ft.train.data import TrainStream
    from scr_ft.train.rows import KeptRows, ManifestImageRows, rows_without_duplicates

    _, marks, path = reference
    manifest = Manifest(path)
    kept = rows_without_duplicates(manifest)
    originals = [r["image"] for r in manifest.rows(["image", "duplicate_of"]) if r["duplicate_of"] is None]
    assert kept is not None and sum(len(k) for k in kept) == len(originals) < len(marks)
    stream = TrainStream(KeptRows(ManifestImageRows(manifest), kept),
                         lambda row: {"h": torch.tensor(list(hashlib.sha256(row["image"]).digest()[:8]))},
                         micro_batch=1, seed=0, rank=0, world_size=1, shuffle_buffer=8)
    seen = sorted(tuple(stream.batch(b)["h"][0].tolist()) for b in range(len(originals)))
    assert seen == sorted(tuple(hashlib.sha256(img).digest()[:8]) for img in originals)


def test_train_leaves_out_the_marked_duplicates(reference, tiny_model, tmp_path):
    import json

    from scr_ft.train.config import TrainConfig
    from scr_ft.train.launch import run_train

    _, marks, path = reference
    kept = sum(m is None for _, m in marks)
    for skip, rows in ((True, kept), (False, len(marks))):
        out = tmp_path / f"run-{skip}"
        cfg = TrainConfig(data=str(path), pretrained=str(tiny_model), output_dir=str(out), cpu=True, batch_size=2,
                          resolution=64, allow_resize=True, num_workers=0, max_steps=1, report_to="none",
                          skip_duplicates=skip,
                          cache_dir=str(tmp_path / "cache"))
        assert run_train(cfg) == 0
        assert json.loads((out / "run.json").read_text())["derived"]["rows"] == rows
