"""What resume and export do with a checkpoint whose bytes are not what COMPLETE.json says, or
whose files do not deserialise, and how a pruned checkpoint is removed whatever a kill left."""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import pytest
import torch

from scr_ft.train.checkpoint import (
    Checkpointer,
    checkpoint_problems,
    list_checkpoints,
    write_complete_marker,
)
from tests.conftest import cli
from tests.train.test_reliability_train import Killed, _Acc, kill_at  # noqa: F401 (kill_at: a fixture)

WEIGHTS = "unet/diffusion_pytorch_model.safetensors"


def _flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[-10] ^= 0xFF  # same size, other bytes: only a sha256 sees it
    path.write_bytes(bytes(data))


def _train(run: Path, trained: Path, *extra) -> int:
    """`scr-ft train` with the shared tiny run's settings (tests/conftest.py trained_run) into `run`."""
    cfg = json.loads((trained / "run.json").read_text())["config"]
    return cli(["train", "--data", cfg["data"], "--pretrained", cfg["pretrained"], "--output-dir", run, "--cpu",
                "--gpus", "1", "--batch-size", "4", "--resolution", "64", "--num-workers", "0",
                "--checkpoint-every", "1", "--log-every", "1", "--report-to", "none", "--ema",
                "--ema-decay", "0.5", "--learning-rate", "1e-3", *extra])


@pytest.fixture
def run_copy(tmp_path, trained_run) -> Path:
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    return run


def test_resume_latest_skips_a_checkpoint_changed_in_place(run_copy, trained_run, caplog):
    _flip_byte(run_copy / "checkpoint-2" / WEIGHTS)
    assert [s for s, _ in list_checkpoints(run_copy)] == [1, 2]  # sizes alone do not see it
    assert _train(run_copy, trained_run, "--resume", "latest", "--max-steps", "3") == 0
    warned = " ".join(r.getMessage() for r in caplog.records if r.levelname == "WARNING")
    assert "checkpoint-2 is damaged" in warned and "diffusion_pytorch_model.safetensors" in warned
    resumed = json.loads((run_copy / "run.json").read_text())["derived"]["resumed_from"]
    assert Path(resumed["checkpoint"]).name == "checkpoint-1" and resumed["step"] == 1
    # step 2 was trained again from checkpoint-1 and replaced the damaged one: every byte verifies
    assert [s for s, _ in list_checkpoints(run_copy)] == [1, 2, 3]
    assert all(not checkpoint_problems(p, hashes=True) for _, p in list_checkpoints(run_copy))
    # and it equals the undamaged original's step 2 (a resume is exact)
    from safetensors.torch import load_file

    new, ref = (load_file(str(r / "checkpoint-2" / WEIGHTS)) for r in (run_copy, trained_run))
    assert all(torch.equal(new[k], ref[k]) for k in ref)


@pytest.mark.parametrize("how", ["step", "path"])
def test_resume_of_an_explicitly_named_damaged_checkpoint_exits_2_naming_the_file(run_copy, trained_run, capsys,
                                                                                   how):
    _flip_byte(run_copy / "checkpoint-2" / WEIGHTS)
    before = sorted(p.name for p in run_copy.iterdir())
    which = "2" if how == "step" else str(run_copy / "checkpoint-2")
    assert _train(run_copy, trained_run, "--resume", which, "--max-steps", "3") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: --resume") and "checkpoint-2 is damaged" in err[-1]
    assert f"{WEIGHTS}: sha256 differs from COMPLETE.json" in err[-1]
    assert sorted(p.name for p in run_copy.iterdir()) == before and not (run_copy / "checkpoint-3").exists()


def test_resume_latest_with_every_checkpoint_damaged_exits_2(run_copy, trained_run, capsys):
    for step in (1, 2):
        _flip_byte(run_copy / f"checkpoint-{step}" / WEIGHTS)
    assert _train(run_copy, trained_run, "--resume", "latest", "--max-steps", "3") == 2
    err = capsys.readouterr().err
    assert "every checkpoint" in err and "checkpoint-2 is damaged" in err and WEIGHTS in err
    assert not (run_copy / "checkpoint-3").exists()  # never a silent restart from step 0


def _garbage_safetensors(path: Path) -> None:
    """A header length field of 2**40 bytes followed by junk, at the file's own size."""
    size = path.stat().st_size
    path.write_bytes(struct.pack("<Q", 2**40) + b"\x00" * (size - 8))


@pytest.mark.parametrize("bad", ["optimizer_pickle", "unet_header", "ema_header", "rng_header", "state_json"])
def test_resume_of_an_undeserialisable_file_exits_2_naming_it(run_copy, trained_run, capsys, bad):
    ckpt = run_copy / "checkpoint-2"
    if bad == "optimizer_pickle":  # a pickle of a non-tensor object where the optimizer state belongs
        import collections

        torch.save(collections.OrderedDict(x=Path("/")), ckpt / "optimizer.pt")
        target = ckpt / "optimizer.pt"
    elif bad == "state_json":
        target = ckpt / "trainer_state.json"
        target.write_text('{"step": 2, "torn')
    else:
        target = ckpt / {"unet_header": WEIGHTS, "ema_header": "unet_ema/diffusion_pytorch_model.safetensors",
                         "rng_header": "rng/rank_00000.safetensors"}[bad]
        _garbage_safetensors(target)
    write_complete_marker(ckpt)  # consistent marker: only the deserialiser can tell
    assert _train(run_copy, trained_run, "--resume", "latest", "--max-steps", "3") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"error: {target}: not a readable checkpoint file"), err[-3:]
    assert "Traceback" not in "\n".join(err) and not (run_copy / "checkpoint-3").exists()


@pytest.mark.parametrize("bad", ["unet_header", "state_json"])
def test_export_of_an_undeserialisable_checkpoint_exits_2_naming_the_file(run_copy, tmp_path, capsys, bad):
    ckpt = run_copy / "checkpoint-2"
    if bad == "state_json":
        target = ckpt / "trainer_state.json"
        target.write_text("{torn")
    else:
        target = ckpt / WEIGHTS
        _garbage_safetensors(target)
    write_complete_marker(ckpt)
    assert cli(["export", ckpt, "--out", tmp_path / "out"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and str(target) in err[-1] and "Traceback" not in "\n".join(err)
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out.*"))


def test_export_of_a_run_whose_newest_checkpoint_is_damaged_refuses_and_names_the_intact_one(run_copy, tmp_path,
                                                                                             capsys):
    _flip_byte(run_copy / "checkpoint-2" / WEIGHTS)
    assert cli(["export", run_copy, "--out", tmp_path / "out"]) == 2
    err = capsys.readouterr().err
    assert "checkpoint-2 is damaged" in err and f"{WEIGHTS}: sha256 differs" in err
    assert "pass --checkpoint 1" in err and not (tmp_path / "out").exists()
    assert cli(["export", run_copy, "--checkpoint", "1", "--out", tmp_path / "out"]) == 0
    assert cli(["export", "--verify", tmp_path / "out"]) == 0


def test_export_does_not_hash_what_it_does_not_read(run_copy, tmp_path):
    from scr_ft.export import export_checkpoint

    _flip_byte(run_copy / "checkpoint-2" / "optimizer.pt")  # only resume reads it
    assert export_checkpoint(run_copy, tmp_path / "out").step == 2


# --- pruning is recognisable at every moment ----------------------------------------------------

def test_kill_at_every_step_of_a_prune_leaves_nothing_the_next_start_keeps(tmp_path, trained_run,
                                                                          kill_at):  # noqa: F811
    n = 0
    while True:
        n += 1
        run = tmp_path / f"run{n}"
        shutil.copytree(trained_run, run, ignore=shutil.ignore_patterns("logs", "*.png"))
        kill_at(n)
        try:
            Checkpointer(run, _Acc(), total_limit=1)._prune()  # removes checkpoint-1
            done = True
        except Killed:
            done = False
        kill_at(None)
        Checkpointer(run, _Acc(), None).clean_partial()  # what the next start does
        left = sorted(p.name for p in run.iterdir() if "checkpoint" in p.name)
        # checkpoint-1 is either untouched (killed before the first step) or gone: never kept half
        assert left in (["checkpoint-1", "checkpoint-2"], ["checkpoint-2"]), (n, left)
        assert all(not checkpoint_problems(run / name, hashes=True) for name in left), (n, left)
        if done:
            break
    assert n > 5  # the rename and each deletion of the prune were kill points


def test_listings_that_name_a_file_outside_their_folder_are_refused(run_copy, tmp_path):
    from scr_ft.checksums import verify_checksums, write_checksums

    outside = tmp_path / "outside.bin"
    outside.write_bytes(b"not part of any checkpoint")
    ckpt = run_copy / "checkpoint-2"
    marker = json.loads((ckpt / "COMPLETE.json").read_text())
    marker["files"]["../../outside.bin"] = {"size": outside.stat().st_size, "sha256": "0" * 64}
    (ckpt / "COMPLETE.json").write_text(json.dumps(marker))
    problems = checkpoint_problems(ckpt, hashes=True)
    assert len(problems) == 1 and "escapes its root" in problems[0], problems
    assert [s for s, _ in list_checkpoints(run_copy)] == [1]
    folder = tmp_path / "export"
    folder.mkdir()
    (folder / "model.bin").write_bytes(b"weights")
    write_checksums(folder)
    with open(folder / "checksums.sha256", "a") as f:
        f.write(f"{'0' * 64}  ../outside.bin\n")
    problems = verify_checksums(folder)
    assert len(problems) == 1 and "escapes its root" in problems[0], problems
