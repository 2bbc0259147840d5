"""Crash safety of training and export: atomic checkpoints under kills at every step of a save or
prune, one writer per run / export, clean errors, and integrity of what training reads."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch

from scr_ft.errors import ConfigError, ManifestError
from scr_ft.lock import HOST, FolderLock, LockHeld
from scr_ft.train.checkpoint import Checkpointer, checkpoint_problems, list_checkpoints, resolve_resume
from scr_ft.train.config import TrainConfig
from tests.conftest import cli


class _Acc:
    """What Checkpointer uses of an accelerate.Accelerator, for one process."""

    is_main_process, process_index, num_processes, scaler = True, 0, 1, None

    def wait_for_everyone(self):
        pass

    def unwrap_model(self, model):
        return model


class Killed(BaseException):
    """kill -9 at a chosen filesystem step (BaseException: no `except Exception` catches it)."""


@pytest.fixture
def kill_at(monkeypatch):
    """kill_at(n): the n-th rename/replace/unlink/rmdir from now raises Killed instead of running."""
    state = {"left": None, "ops": 0}

    def wrap(name):
        real = getattr(os, name)

        def op(*args, **kwargs):
            state["ops"] += 1
            if state["left"] is not None:
                state["left"] -= 1
                if state["left"] == 0:
                    raise Killed(name)
            return real(*args, **kwargs)

        monkeypatch.setattr(os, name, op)

    for name in ("replace", "rename", "unlink", "remove", "rmdir"):
        wrap(name)

    def arm(n):
        state["left"], state["ops"] = n, 0

    arm.state = state
    return arm


def _parts(tiny_model, seed):
    from diffusers import UNet2DConditionModel

    unet = UNet2DConditionModel.from_pretrained(tiny_model, subfolder="unet")
    torch.manual_seed(seed)
    with torch.no_grad():
        for p in unet.parameters():
            p.add_(torch.randn_like(p) * 0.01)
    opt = torch.optim.AdamW(unet.parameters(), lr=1e-3)
    return unet, opt, torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)


def _save(run, tiny_model, step, seed, limit=None):
    unet, opt, sched = _parts(tiny_model, seed)
    return Checkpointer(run, _Acc(), limit).save(step, unet, opt, sched, None, {"config": {}, "seed": seed})


def _complete(path: Path) -> bool:
    return not checkpoint_problems(path, hashes=True) and (path / "unet" / "diffusion_pytorch_model.safetensors").is_file()


def _sweep(tmp_path, tiny_model, kill_at, prepare, act, check):
    """Run `act` with a kill at its 1st, 2nd, ... filesystem step until it completes; `check` each."""
    n = 0
    while True:
        n += 1
        run = tmp_path / f"run{n}"
        prepare(run)
        kill_at(n)
        try:
            act(run)
            done = True
        except Killed:
            done = False
        kill_at(None)
        check(run, done)
        Checkpointer(run, _Acc(), None).clean_partial()  # what the next start does, before --resume latest
        check(run, done)
        assert resolve_resume(run, "latest") == run / f"checkpoint-{max(s for s, _ in list_checkpoints(run))}"
        assert not list(run.glob(".checkpoint-*")), "clean_partial left a partial checkpoint"
        if done:
            return n - 1


# --- 2. checkpoint replace and prune are atomic ------------------------------------------------

@pytest.mark.slow
def test_kill_at_every_step_of_replacing_a_checkpoint_keeps_a_complete_one(tmp_path, tiny_model, kill_at):
    # a run resumed from checkpoint-6 saves step 9 again while the old checkpoint-9 exists
    def prepare(run):
        _save(run, tiny_model, 6, seed=6)
        _save(run, tiny_model, 9, seed=9)

    def check(run, done):
        steps = dict(list_checkpoints(run))
        assert all(_complete(p) for p in steps.values())
        if 9 not in steps:  # killed between the two renames: the old one waits aside for clean_partial
            steps[9] = run / ".checkpoint-9.old"
            assert _complete(steps[9]) and not (run / "checkpoint-9").exists()
        assert json.loads((steps[9] / "trainer_state.json").read_text())["seed"] in ((9, 10) if not done else (10,))

    kills = _sweep(tmp_path, tiny_model, kill_at, prepare, lambda run: _save(run, tiny_model, 9, seed=10), check)
    print(f"replace: {kills} kill points, each recovered")
    assert kills >= 5  # every write, rename and delete of the save was a kill point


@pytest.mark.slow
def test_kill_at_every_step_of_pruning_never_counts_a_partial_checkpoint(tmp_path, tiny_model, kill_at):
    def prepare(run):
        _save(run, tiny_model, 3, seed=3, limit=2)
        _save(run, tiny_model, 6, seed=6, limit=2)

    def check(run, done):
        found = list_checkpoints(run)
        assert all(_complete(p) for _, p in found)
        assert {6} <= {s for s, _ in found} and (not done or [s for s, _ in found] == [6, 9])

    kills = _sweep(tmp_path, tiny_model, kill_at, prepare,
                   lambda run: _save(run, tiny_model, 9, seed=9, limit=2), check)
    print(f"prune: {kills} kill points, each recovered")
    assert kills > 10  # including each file rmtree deletes while pruning checkpoint-3


def test_a_checkpoint_without_its_marker_or_weights_is_not_listed(tmp_path, tiny_model):
    ckpt = _save(tmp_path / "run", tiny_model, 4, seed=0)
    assert list_checkpoints(tmp_path / "run") == [(4, ckpt)]
    (ckpt / "unet" / "diffusion_pytorch_model.safetensors").unlink()
    assert list_checkpoints(tmp_path / "run") == []
    with pytest.raises(FileNotFoundError, match="diffusion_pytorch_model.safetensors is missing"):
        resolve_resume(tmp_path / "run", str(ckpt))


# --- 8. export: clean errors, resolved --pretrained ---------------------------------------------

def test_export_of_a_checkpoint_missing_its_unet_weights_is_a_clean_error(tmp_path, trained_run, capsys):
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    (run / "checkpoint-2" / "unet" / "diffusion_pytorch_model.safetensors").unlink()
    assert cli(["export", run / "checkpoint-2", "--out", tmp_path / "out"]) == 2
    err = capsys.readouterr().err
    assert "not a complete checkpoint" in err and "diffusion_pytorch_model.safetensors" in err
    assert not (tmp_path / "out").exists()
    # the run folder: export falls back to the newest complete checkpoint
    assert cli(["export", run, "--out", tmp_path / "out"]) == 0
    assert "checkpoint-1 (step 1)" in (tmp_path / "out" / "README.md").read_text()


def test_export_of_a_damaged_checkpoint_names_the_file(tmp_path, trained_run):
    from scr_ft.export import ExportError, export_checkpoint

    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    weights = run / "checkpoint-2" / "unet" / "diffusion_pytorch_model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-10] ^= 0xFF  # same size, other bytes
    weights.write_bytes(bytes(data))
    with pytest.raises(ExportError, match="unet/diffusion_pytorch_model.safetensors: sha256 differs"):
        export_checkpoint(run, tmp_path / "out", checkpoint=2)


def test_export_leftovers_are_removed_and_a_set_aside_export_restored(tmp_path, trained_run):
    from scr_ft.export import export_checkpoint

    out = tmp_path / "model"
    export_checkpoint(trained_run, out, checkpoint=1)
    dead = 2**22 + 17  # above the usual pid range, not running
    (tmp_path / f".model.export-{dead}.tmp").mkdir()
    (tmp_path / f".model.export-{dead}.tmp" / "big.safetensors").write_bytes(b"x" * 1000)
    out.rename(tmp_path / f".model.old-{dead}")  # killed between the two renames of --overwrite
    export_checkpoint(trained_run, out, checkpoint=2, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".model.")) == []
    assert "checkpoint-2" in (out / "README.md").read_text()


def test_second_export_to_the_same_folder_exits_2(tmp_path, trained_run, capsys):
    out = tmp_path / "model"
    with FolderLock(tmp_path, "export", name=".model.export.lock"):
        assert cli(["export", trained_run, "--out", out]) == 2
    assert f"pid {os.getpid()} on {HOST}" in capsys.readouterr().err and not out.exists()


def test_run_json_stores_the_resolved_pretrained_path(tmp_path, tiny_model, manifest, run_trainer, monkeypatch):
    monkeypatch.chdir(tiny_model.parent)
    cfg = TrainConfig(data=str(manifest), pretrained=tiny_model.name, output_dir=str(tmp_path / "run"), cpu=True,
                      gpus=1, batch_size=2, resolution=64, num_workers=0, max_steps=1, report_to="none")
    run_trainer(cfg)
    saved = json.loads((tmp_path / "run" / "run.json").read_text())["config"]["pretrained"]
    assert saved == str(tiny_model.resolve())
    monkeypatch.chdir(tmp_path)  # export from another working directory finds the base model
    from scr_ft.export import export_checkpoint

    assert export_checkpoint(tmp_path / "run", tmp_path / "out").base == str(tiny_model.resolve())


def test_train_yaml_values_are_typed_like_every_config(tmp_path):
    path = tmp_path / "t.yaml"
    path.write_text("learning_rate: 1e-4\nmax_steps: 10\n")  # PyYAML reads 1e-4 as a string
    cfg = TrainConfig.from_yaml(path)
    assert cfg.learning_rate == 1e-4 and isinstance(cfg.learning_rate, float)
    path.write_text("learning_rate: fast\nmax_steps: '10'\nema: 1\ngpus: two\n")
    with pytest.raises(ConfigError) as e:
        TrainConfig.from_yaml(path)
    text = str(e.value)
    for key in ("learning_rate: expected a number, got 'fast'", "max_steps: expected an integer",
                "ema: expected true/false", "gpus: expected"):
        assert key in text
    assert str(path) in text


# --- 1. one writer per run folder -----------------------------------------------------------------

def test_second_train_into_a_busy_run_folder_exits_2(tmp_path, tiny_model, manifest, capsys):
    run = tmp_path / "run"
    with FolderLock(run, "train"):
        assert cli(["train", "--data", manifest, "--pretrained", tiny_model, "--output-dir", run, "--cpu",
                    "--gpus", "1", "--max-steps", "1", "--batch-size", "2", "--resolution", "64",
                    "--report-to", "none"]) == 2
    err = capsys.readouterr().err
    assert f"pid {os.getpid()} on {HOST}" in err and not (run / "run.json").exists()
    with pytest.raises(LockHeld), FolderLock(run, "first"):
        FolderLock(run, "second").acquire()


# --- 9. integrity on the read side ----------------------------------------------------------------

def _tampered_copy(manifest: Path, dst: Path) -> Path:
    # without the latent cache other tests may have built in the shared manifest: the tampered
    # shard must be read again
    shutil.copytree(manifest, dst, ignore=shutil.ignore_patterns("latent_cache"))
    shard = dst / "shards" / "shard-00000.parquet"
    table = pq.read_table(shard)
    pq.write_table(table.take(list(range(table.num_rows))[::-1]), shard)  # valid Parquet, other bytes
    return dst


@pytest.mark.parametrize("cache_latents", [False, True], ids=["image_path", "cached_default"])
def test_training_refuses_a_shard_whose_bytes_changed(tmp_path, tiny_model, manifest, cache_latents):
    from scr_ft.train.launch import run_train

    data = _tampered_copy(manifest, tmp_path / "m")
    cfg = TrainConfig(data=str(data), pretrained=str(tiny_model), output_dir=str(tmp_path / "run"), cpu=True,
                      gpus=1, batch_size=2, resolution=64, num_workers=0, max_steps=1, report_to="none",
                      cache_latents=cache_latents)
    with pytest.raises(ManifestError, match="shard-00000.parquet: sha256 differs"):
        run_train(cfg)
    assert not list((tmp_path / "run").glob("checkpoint-*"))


def test_latent_cache_refuses_a_shard_whose_bytes_changed(tmp_path, tiny_model, manifest):
    from scr_ft.train.cache import cache_latents

    data = _tampered_copy(manifest, tmp_path / "m")
    with pytest.raises(ManifestError, match="shard-00000.parquet: sha256 differs"):
        cache_latents(str(data), str(tiny_model), 64, str(tmp_path / "cache"), cpu=True)


def test_an_explicit_cache_dir_from_another_vae_is_refused(tmp_path, tiny_model, manifest, run_trainer):
    from scr_ft.models import build_tiny_pipeline
    from scr_ft.train.cache import cache_latents

    cache = cache_latents(str(manifest), str(tiny_model), 64, str(tmp_path / "cache"), cpu=True)
    other = tmp_path / "other_model"
    build_tiny_pipeline(other, seed=1)
    cfg = TrainConfig(data=str(manifest), pretrained=str(other), output_dir=str(tmp_path / "run"), cpu=True,
                      gpus=1, batch_size=2, resolution=64, num_workers=0, max_steps=1, report_to="none",
                      cache_latents=True, cache_dir=str(cache))
    with pytest.raises(ManifestError, match="built with another VAE/text encoder"):
        run_trainer(cfg)
    with pytest.raises(ManifestError, match="another VAE/text encoder"):
        cache_latents(str(manifest), str(other), 64, str(cache), cpu=True)


def test_dataloader_workers_end_with_their_killed_rank(tmp_path):
    """kill -9 of a training process leaves none of its DataLoader workers behind, even one that is
    inside a long read (torch's own parent check runs only between batches)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    script = (
        "import time, torch\n"
        "from torch.utils.data import IterableDataset\n"
        "from scr_ft.train.data import make_loader\n"
        "class Stalls(IterableDataset):\n"
        "    def __iter__(self):\n"
        "        yield {'x': torch.zeros(1)}\n"
        "        time.sleep(600)  # a read that never returns\n"
        "        yield {'x': torch.zeros(1)}\n"
        "it = iter(make_loader(Stalls(), 2, False))\n"
        "next(it)\n"
        "print(' '.join(str(w.pid) for w in it._workers), flush=True)\n"
        "time.sleep(600)\n")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        pids = [int(p) for p in proc.stdout.readline().split()]
        assert len(pids) == 2
        proc.send_signal(signal.SIGKILL)
        proc.wait()

        def alive(pid: int) -> bool:
            try:
                with open(f"/proc/{pid}/stat") as f:
                    return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has ended
            except FileNotFoundError:
                return False

        deadline = time.monotonic() + 30  # a bound on the wait, not a timing claim: it ends at once
        while any(alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(alive(p) for p in pids), [p for p in pids if alive(p)]
    finally:
        proc.kill()
        for pid in pids if "pids" in locals() else []:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
