"""Start training on 1..N processes, and guard against the known launcher traps.

`scr-ft train --gpus N` re-starts itself as N processes through `torch.distributed.run` (one per
GPU; with --cpu, N gloo processes). When the process was already started by a launcher
(torchrun, `accelerate launch`, srun + torchrun on several nodes: see jobs/), it trains directly
and the trainer checks that the group it joined has the size that was asked for.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import torch

from ..fs import write_bytes_atomic, write_json_atomic
from .components import check_pretrained
from .config import TrainConfig, resolve_pretrained
from .distributed import launched_externally
from .errors import LaunchError, TrainingDiverged
from .hooks import CheckpointHook
from .rows import open_training_manifest, training_resolution
from .run_layout import DIVERGED_FILE, LAUNCH_CONFIG

log = logging.getLogger("scr_ft.train")

# set for the ranks `scr-ft train --gpus N` starts: their parent already holds the run's lock
LOCK_HELD_ENV = "SCR_FT_RUN_LOCK_HELD"
# torchrun, started so that it (and through its own parent-death setting, each rank) ends with us;
# PARENT_PID_ENV carries the pid each process must outlive (its parent's, read before the start)
PARENT_PID_ENV = "SCR_FT_PARENT_PID"
_TORCHRUN = ("import os, runpy, sys; from scr_ft.lock import die_with_parent; "
             f"p = os.environ.get('{PARENT_PID_ENV}'); die_with_parent(int(p) if p else None); "
             f"os.environ['{PARENT_PID_ENV}'] = str(os.getpid()); "
             "sys.argv[0] = 'torchrun'; runpy.run_module('torch.distributed.run', run_name='__main__')")


def resolve_processes(cfg: TrainConfig) -> int:
    """Processes to start on this node; a clear error when the GPUs are not there.

    Raises:
        LaunchError: fewer GPUs than asked for (without --cpu), or a multi-node run not started
            by a launcher.
    """
    if cfg.nodes > 1:
        raise LaunchError(
            f"--nodes {cfg.nodes}: start multi-node runs with a launcher on every node "
            "(jobs/slurm/train.sbatch, jobs/torchrun.sh); `scr-ft train` alone starts one node"
        )
    if cfg.cpu:
        return cfg.gpus or 1
    count = torch.cuda.device_count()
    want = cfg.gpus or count
    if count == 0:
        raise LaunchError(
            f"--gpus {want or 1}: this machine has no CUDA device. Add --cpu to run "
            f"{want or 1} DDP process(es) on CPU (gloo; slow, for tests and demos)."
        )
    if want > count:
        raise LaunchError(f"--gpus {want}: only {count} CUDA device(s) visible (CUDA_VISIBLE_DEVICES?)")
    return want


def check_tracker(cfg: TrainConfig) -> None:
    """Fail before any model loads when the chosen tracker is not installed.

    Raises:
        LaunchError: --report-to tensorboard without tensorboard, or wandb without wandb.
    """
    import importlib.util

    if "tensorboard" in cfg.trackers() and not any(
        importlib.util.find_spec(m) for m in ("tensorboard", "tensorboardX")
    ):
        raise LaunchError("--report-to tensorboard needs tensorboard: pip install 'scr-ft[train]' "
                          "(or pass --report-to none)")
    if "wandb" in cfg.trackers() and importlib.util.find_spec("wandb") is None:
        raise LaunchError("--report-to wandb needs wandb: pip install 'scr-ft[wandb]' (or pass --report-to none)")


def run_worker(cfg: TrainConfig, on_checkpoint: list[CheckpointHook] | None = None) -> dict:
    """Train in this process (one rank of the group, or the only one)."""
    from .finetune import Trainer

    trainer = Trainer(cfg, on_checkpoint)
    trainer.setup()
    try:
        return trainer.train()
    except TrainingDiverged as e:
        # torchrun reports any failed rank as exit 1: rank 0 leaves the reason for our launcher (_start)
        if launched_externally() and int(os.environ.get("RANK", "0")) == 0:
            marker = Path(cfg.output_dir) / DIVERGED_FILE
            write_json_atomic(marker, {"message": str(e)})
        raise
    finally:
        trainer.cleanup()


def verify_shards(manifest) -> None:
    """Every shard's sha256 against manifest.json, before any training step reads it.

    Raises:
        ManifestError: naming the shard whose bytes changed.
    """
    from ..errors import ManifestError

    problems = manifest.verify()
    if problems:
        raise ManifestError(f"--data {manifest.root}: " + "; ".join(problems[:5])
                            + " (rebuild those shards: scr-ft build-dataset ... --resume after deleting them)")


def _run_lock(cfg: TrainConfig):
    """The run folder's lock, taken by the process that owns the run (global rank 0 or our launcher)."""
    from contextlib import nullcontext

    from ..lock import FolderLock

    if os.environ.get(LOCK_HELD_ENV) == str(Path(cfg.output_dir).resolve()):
        return nullcontext()
    if launched_externally() and int(os.environ.get("RANK", "0")) != 0:
        return nullcontext()
    return FolderLock(cfg.output_dir, "train")


def run_train(cfg: TrainConfig, on_checkpoint: list[CheckpointHook] | None = None) -> int:
    """Entry point of `scr-ft train`: validate, then train here or start the processes.

    `on_checkpoint`: hooks run after each checkpoint in this process. The processes this one
    starts are `python -m scr_ft.cli train`, which make their own from the config.
    """
    cfg.validate()
    cfg.pretrained = resolve_pretrained(cfg.pretrained)  # the ranks and run.json get the absolute path
    # cheap checks first, in the parent: nothing is spawned for a bad path or manifest
    manifest = open_training_manifest(cfg.data)
    # the manifest's image_size unless --resolution says otherwise (refused unless --allow-resize):
    # the ranks, run.json, the latent cache and --probe-every all read the resolved side
    cfg.resolution = training_resolution(manifest, cfg.resolution, cfg.allow_resize)
    check_pretrained(cfg.pretrained)
    check_tracker(cfg)
    if launched_externally() and os.environ.get(LOCK_HELD_ENV):
        from ..lock import die_with_parent

        parent = os.environ.get(PARENT_PID_ENV)
        die_with_parent(int(parent) if parent else None)  # a rank of ours: it ends when torchrun ends
    with _run_lock(cfg):
        if not cfg.cache_latents:  # the latent cache verifies each shard as it encodes it
            verify_shards(manifest)
        return _start(cfg, on_checkpoint)


def _start(cfg: TrainConfig, on_checkpoint: list[CheckpointHook] | None) -> int:
    if launched_externally():
        if cfg.cpu:  # accelerate then joins the launcher's group on gloo instead of one CPU process
            os.environ.setdefault("ACCELERATE_USE_CPU", "1")
        run_worker(cfg, on_checkpoint)
        return 0
    cfg.gpus = resolve_processes(cfg)
    if cfg.gpus == 1:
        run_worker(cfg, on_checkpoint)
        return 0
    path = Path(cfg.output_dir) / LAUNCH_CONFIG
    write_bytes_atomic(path, cfg.to_json().encode())
    cmd = [
        sys.executable, "-c", _TORCHRUN, "--standalone", f"--nproc_per_node={cfg.gpus}",
        "-m", "scr_ft.cli", "train", "--from-config", str(path),
    ]
    env = dict(os.environ)
    env[LOCK_HELD_ENV] = str(Path(cfg.output_dir).resolve())
    env[PARENT_PID_ENV] = str(os.getpid())
    if cfg.cpu:
        env["ACCELERATE_USE_CPU"] = "1"  # with torchrun this gives real gloo DDP on CPU
    diverged = Path(cfg.output_dir) / DIVERGED_FILE
    diverged.unlink(missing_ok=True)  # a marker from an earlier launch says nothing about this one
    log.info("starting %d processes: torchrun %s", cfg.gpus, " ".join(cmd[3:]))
    returncode = subprocess.run(cmd, env=env, check=False).returncode
    if returncode != 0 and diverged.is_file():
        raise TrainingDiverged(json.loads(diverged.read_text())["message"])  # exit code 3, as in one process
    return returncode
