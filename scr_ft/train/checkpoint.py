"""Checkpoints that hold everything needed to resume bit-identically, written atomically.

    RUN/checkpoint-<step>/
      unet/                       diffusers format (UNet2DConditionModel.from_pretrained loads it)
      unet_ema/                   only with --ema, same format
      optimizer.pt                AdamW state (tensors only; loaded with weights_only=True)
      scheduler.json              LR scheduler state
      grad_scaler.json            fp16 loss-scaler state (fp16 runs only)
      rng/rank_00000.safetensors  torch CPU (+CUDA) generator state of every rank
      rng/rank_00000.json         Python `random` state of every rank, and the SHA-256 of the U-Net
                                  weights that rank holds (DDP replicas must agree)
      trainer_state.json          step, data position, batch plan, world size, per-rank weight
                                  digests, resolved config
      COMPLETE.json               size and sha256 of every other file; written last

A checkpoint counts only when COMPLETE.json is there and every file it lists has its size. It
is written into `.checkpoint-<step>.tmp/` and renamed when every rank has finished. Replacing a
checkpoint of the same step renames the old one aside, renames the new one in, then deletes the
old; pruning renames it to `.checkpoint-<step>.pruning` first, then deletes that. So a kill -9 at
any moment leaves each checkpoint-<step>/ complete or not counted, every partial folder has a name
the next start removes, and the last complete checkpoint is never deleted before its successor is
in place. Listing checks sizes only (cheap, done at every save); resuming hashes the checkpoint it
picks against COMPLETE.json first, so a file changed in place (same size) is never trained on.
Only rank 0 writes shared files; each rank writes only its own RNG files. Every file is JSON or
safetensors except optimizer.pt, a `torch.save` of the optimizer's state dict (tensors and plain
values), read back with `torch.load(weights_only=True)`, which refuses anything else.
"""

from __future__ import annotations

import hashlib
import json
import logging
import random
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import torch

from ..fs import seal, sealed_problems, write_json_atomic
from .errors import CheckpointError, ReplicaMismatch
from .run_layout import (
    CKPT_PREFIX,
    CKPT_RE,
    COMPLETE_FILE,
    EMA_UNET_DIR,
    GRAD_SCALER_FILE,
    OPTIMIZER_FILE,
    RNG_DIR,
    SCHEDULER_FILE,
    STATE_FILE,
    UNET_DIR,
    rng_files,
)

log = logging.getLogger(__name__)

__all__ = ["CKPT_PREFIX", "COMPLETE_FILE", "STATE_FILE", "CheckpointError", "Checkpointer", "checkpoint_problems",
           "list_checkpoints", "newest_intact", "read_checkpoint_file", "resolve_resume", "write_complete_marker"]

PRUNING_SUFFIX = ".pruning"  # .checkpoint-<step>.pruning: a checkpoint whose deletion began
_T = TypeVar("_T")


def write_complete_marker(ckpt: Path) -> None:
    """List every file of the checkpoint with size and sha256; written last, atomically."""
    seal(ckpt, COMPLETE_FILE)


def checkpoint_problems(ckpt: str | Path, hashes: bool = False, only: tuple[str, ...] | None = None) -> list[str]:
    """Why `ckpt` is not a complete checkpoint (empty list: it is). Sizes always; sha256 with `hashes`
    (of the files whose relative path starts with one of `only`, when given)."""
    marker = Path(ckpt) / COMPLETE_FILE
    if not marker.is_file():
        return [f"no {COMPLETE_FILE} (the save or a prune was interrupted)"]
    try:
        files = json.loads(marker.read_text())["files"]
        if not all(isinstance(e, dict) and "size" in e for e in files.values()):
            raise TypeError("every file needs its size")
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        return [f"{COMPLETE_FILE} is unreadable ({e})"]
    return sealed_problems(ckpt, files, COMPLETE_FILE, hashes=hashes, only=only, missing="{name} is missing")


def list_checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """Complete checkpoints in a run folder (marker present, every size right), oldest first."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    found = []
    for p in run_dir.iterdir():
        m = CKPT_RE.match(p.name)
        if m and p.is_dir():
            if checkpoint_problems(p):
                log.info("not a complete checkpoint, ignored: %s (%s)", p, "; ".join(checkpoint_problems(p)[:3]))
                continue
            found.append((int(m.group(1)), p))
    return sorted(found)


def newest_intact(run_dir: str | Path) -> tuple[Path | None, list[tuple[Path, list[str]]]]:
    """(newest complete checkpoint whose every sha256 matches COMPLETE.json or None, the newer
    damaged ones with their problems). Hashes each candidate, newest first, until one is intact."""
    damaged = []
    for _, path in reversed(list_checkpoints(run_dir)):
        problems = checkpoint_problems(path, hashes=True)
        if not problems:
            return path, damaged
        damaged.append((path, problems))
    return None, damaged


def _damaged(path: Path, problems: list[str]) -> str:
    return f"{path} is damaged: " + "; ".join(problems[:5])


def resolve_resume(run_dir: str | Path, resume: str | None) -> Path | None:
    """`latest` -> the newest intact checkpoint (None if there is none); a step number N ->
    RUN/checkpoint-N; a path is kept whole. The chosen checkpoint is hashed against COMPLETE.json
    (for SD-1.5 that reads ~10-14 GB once per resume, seconds to a minute: cheap next to the run,
    and a file changed in place is otherwise trained on and saved again under a fresh marker).

    Raises:
        FileNotFoundError: the given checkpoint is missing or incomplete.
        CheckpointError: the given checkpoint is damaged (naming the file), or with `latest` every
            complete checkpoint is.
    """
    if not resume:
        return None
    if resume == "latest":
        path, damaged = newest_intact(run_dir)
        for bad, problems in damaged:
            log.warning("--resume latest: skipping %s (kept for inspection)%s", _damaged(bad, problems),
                        f"; resuming from {path.name}" if path else "")
        if path is None and damaged:
            raise CheckpointError(f"--resume latest: every checkpoint in {run_dir} is damaged; "
                                  + "; ".join(_damaged(b, p) for b, p in damaged[:3])
                                  + " (restore them, or move them away to start from step 0)")
        return path
    path = (Path(run_dir) / f"{CKPT_PREFIX}{int(resume)}" if resume.isdigit()
            else Path(resume).expanduser()).resolve()
    problems = checkpoint_problems(path) if path.is_dir() else ["no such folder"]
    if problems:
        raise FileNotFoundError(f"--resume {resume}: {path} is not a complete checkpoint: {'; '.join(problems[:5])}")
    problems = checkpoint_problems(path, hashes=True)
    if problems:
        raise CheckpointError(f"--resume {resume}: {_damaged(path, problems)}")
    return path


def read_checkpoint_file(path: str | Path, load: Callable[[Path], _T]) -> _T:
    """`load(path)`, with whatever the deserialiser raises for bad bytes (a pickle that
    weights_only refuses, a safetensors header of 2**40 bytes, torn JSON) as one CheckpointError
    naming the file."""
    path = Path(path)
    try:
        return load(path)
    except Exception as e:  # each loader has its own error types (UnpicklingError, SafetensorError, ...)
        detail = (str(e).strip().splitlines() or [""])[0][:300]
        raise CheckpointError(f"{path}: not a readable checkpoint file ({type(e).__name__}: {detail})") from e


def _read_json(path: Path) -> Any:
    return read_checkpoint_file(path, lambda p: json.loads(p.read_text()))


def state_dict_digest(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 over names, dtypes, shapes and raw bytes, in name order: equal iff the weights are equal."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy())  # the buffer itself, no copy
    return h.hexdigest()


def _rng_state() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    tensors = {"torch_cpu": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"torch_cuda_{i}"] = s
    version, internal, gauss = random.getstate()
    return tensors, {"python_random": [version, list(internal), gauss]}


def _set_rng_state(tensors: dict[str, torch.Tensor], extra: dict[str, Any]) -> None:
    torch.set_rng_state(tensors["torch_cpu"])
    cuda = [tensors[k] for k in sorted(tensors) if k.startswith("torch_cuda_")]
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda[: torch.cuda.device_count()])
    version, internal, gauss = extra["python_random"]
    random.setstate((version, tuple(internal), gauss))


class Checkpointer:
    """Save/load training state through an `accelerate.Accelerator` (for rank and barriers)."""

    def __init__(self, run_dir: str | Path, accelerator, total_limit: int | None):
        self.run_dir = Path(run_dir)
        self.acc = accelerator
        self.total_limit = total_limit

    def save(self, step: int, unet, optimizer, lr_scheduler, ema, state: dict[str, Any]) -> Path:
        """Collective: every rank must call it at the same step."""
        from safetensors.torch import save_file

        acc = self.acc
        tmp = self.run_dir / f".{CKPT_PREFIX}{step}.tmp"
        final = self.run_dir / f"{CKPT_PREFIX}{step}"
        if acc.is_main_process:
            shutil.rmtree(tmp, ignore_errors=True)
            (tmp / RNG_DIR).mkdir(parents=True)
        acc.wait_for_everyone()
        tensors, extra = _rng_state()
        rank, world = acc.process_index, acc.num_processes
        model = acc.unwrap_model(unet)
        # every rank records what it holds, so a replica that drifted (a broken all-reduce, two
        # groups that never met) is caught here rather than in a later evaluation
        extra.update(rank=rank, world_size=world, unet_sha256=state_dict_digest(model.state_dict()))
        rng_tensors, rng_json = rng_files(rank)
        save_file(tensors, str(tmp / rng_tensors))
        write_json_atomic(tmp / rng_json, extra)
        if acc.is_main_process:
            model.save_pretrained(str(tmp / UNET_DIR), safe_serialization=True)
            if ema is not None:
                ema.save_pretrained(model, tmp / EMA_UNET_DIR)
            torch.save(optimizer.state_dict(), tmp / OPTIMIZER_FILE)
            write_json_atomic(tmp / SCHEDULER_FILE, lr_scheduler.state_dict())
            if acc.scaler is not None:  # fp16 loss scale: part of the exact state
                write_json_atomic(tmp / GRAD_SCALER_FILE, acc.scaler.state_dict())
        acc.wait_for_everyone()
        # every rank reads every digest, so all ranks stop together instead of hanging in a barrier
        digests = [json.loads((tmp / rng_files(r)[1]).read_text())["unet_sha256"]
                   for r in range(world)]
        if len(set(digests)) != 1:
            raise ReplicaMismatch(
                f"step {step}: the {world} ranks hold different U-Net weights ({digests}); the processes "
                "did not train as one DDP group. The checkpoint was not written."
            )
        if acc.is_main_process:
            write_json_atomic(tmp / STATE_FILE, {**state, "step": step, "world_size": world,
                                                 "unet_sha256": digests[0]})
            write_complete_marker(tmp)
        acc.wait_for_everyone()
        if acc.is_main_process:
            old = self.run_dir / f".{CKPT_PREFIX}{step}.old"
            if final.exists():  # the same step saved again (a run resumed from it): replace it
                shutil.rmtree(old, ignore_errors=True)
                final.rename(old)  # aside, not deleted: a kill now leaves it to be restored
            tmp.rename(final)
            shutil.rmtree(old, ignore_errors=True)
            self._prune()
        acc.wait_for_everyone()
        return final

    def clean_partial(self) -> None:
        """Undo what a kill during a save or prune left (main process only).

        A checkpoint set aside for its replacement comes back when the replacement is not in
        place; half-written `.tmp` folders and checkpoints whose prune began (`.pruning`) are removed.
        """
        if not (self.acc.is_main_process and self.run_dir.is_dir()):
            return
        for old in self.run_dir.glob(f".{CKPT_PREFIX}*.old"):
            final = self.run_dir / old.name[1:-len(".old")]
            if not checkpoint_problems(final):
                shutil.rmtree(old, ignore_errors=True)
            elif not checkpoint_problems(old):
                shutil.rmtree(final, ignore_errors=True)
                old.rename(final)
                log.warning("restored %s: the save that was replacing it did not finish", final)
        for p in self.run_dir.glob(f".{CKPT_PREFIX}*.tmp"):
            shutil.rmtree(p, ignore_errors=True)
            log.warning("removed the incomplete checkpoint %s", p)
        for p in self.run_dir.glob(f".{CKPT_PREFIX}*{PRUNING_SUFFIX}"):
            shutil.rmtree(p, ignore_errors=True)
            log.warning("removed %s: its removal (pruning) was interrupted", p)
        for p in self.run_dir.glob(f"{CKPT_PREFIX}*"):
            # legacy checkpoints (no marker, from before COMPLETE.json) keep their trainer_state.json;
            # so did one pruned by older versions (marker deleted first) when a kill hit between its
            # first two deletions: indistinguishable, so it is kept (list_checkpoints ignores it)
            if CKPT_RE.match(p.name) and p.is_dir() and not (p / COMPLETE_FILE).is_file() \
                    and not (p / STATE_FILE).is_file():
                shutil.rmtree(p, ignore_errors=True)
                log.warning("removed %s: its removal (pruning) was interrupted", p)

    def _prune(self) -> None:
        if self.total_limit is None:
            return
        ckpts = list_checkpoints(self.run_dir)
        for _, path in ckpts[: max(0, len(ckpts) - self.total_limit)]:
            # one atomic rename first: from then on the folder is neither counted nor mistaken for a
            # checkpoint from before COMPLETE.json, whatever part of it a kill leaves
            doomed = path.with_name(f".{path.name}{PRUNING_SUFFIX}")
            shutil.rmtree(doomed, ignore_errors=True)
            path.rename(doomed)
            shutil.rmtree(doomed, ignore_errors=True)
            log.info("removed old checkpoint %s (--checkpoints-total-limit %d)", path, self.total_limit)

    def _restore_rng(self, path: Path, state: dict[str, Any], seed: int) -> None:
        """Restore this rank's global RNG, or say exactly what happens instead.

        Noise, timesteps and data order never read the global RNG (they derive from seed, rank and
        step), so they are right at any world size; only code outside our generators could see it.
        Saved states belong to ranks of the saving run's world: after a world-size change they are
        not reused under another rank's role, and every rank re-seeds from (seed, rank, step).
        """
        rank, world = self.acc.process_index, self.acc.num_processes
        saved_world = int(state.get("world_size", world))
        rng_t, rng_j = (path / name for name in rng_files(rank))
        if saved_world == world and rng_t.is_file() and rng_j.is_file():
            from safetensors.torch import load_file

            _set_rng_state(read_checkpoint_file(rng_t, lambda p: load_file(str(p))), _read_json(rng_j))
            return
        step = int(state["step"])
        digest = hashlib.sha256(f"scr-ft-global:{seed}:{rank}:{step}".encode()).digest()
        fresh = int.from_bytes(digest[:8], "little") & (2**63 - 1)
        torch.manual_seed(fresh)
        random.seed(fresh)
        if saved_world != world:
            why = (f"saved with world size {saved_world}, resumed with world size {world}: "
                   + (f"rank {rank} has no saved RNG state" if rank >= saved_world
                      else f"rank {rank}'s saved RNG state belongs to the old {saved_world}-rank split"))
        else:
            why = f"rank {rank}'s RNG files are missing (world size {world})"
        log.warning("%s: %s; global torch/python RNG of rank %d re-seeded from (seed %d, rank %d, step %d) "
                    "instead of restored (noise, timesteps and data order do not use it)",
                    path, why, rank, seed, rank, step)

    @staticmethod
    def read_state(path: str | Path) -> dict[str, Any]:
        return _read_json(Path(path) / STATE_FILE)

    @staticmethod
    def load_unet_weights(path: str | Path, unet) -> None:
        from safetensors.torch import load_file

        weights = Path(path) / UNET_DIR / "diffusion_pytorch_model.safetensors"
        read_checkpoint_file(weights, lambda p: unet.load_state_dict(load_file(str(p)), strict=True))

    def load(self, path: str | Path, optimizer, lr_scheduler, ema, seed: int) -> dict[str, Any]:
        """Restore optimizer, scheduler, EMA and this rank's RNG; returns trainer_state.json.

        The U-Net weights are loaded separately, before the model is wrapped for DDP.
        """

        path = Path(path)
        state = self.read_state(path)
        # weights_only: a pickle of anything but tensors and plain values is refused, not run
        read_checkpoint_file(path / OPTIMIZER_FILE, lambda p: optimizer.load_state_dict(
            torch.load(p, map_location="cpu", weights_only=True)))
        lr_scheduler.load_state_dict(_read_json(path / SCHEDULER_FILE))
        if self.acc.scaler is not None and (path / GRAD_SCALER_FILE).is_file():
            self.acc.scaler.load_state_dict(_read_json(path / GRAD_SCALER_FILE))
        if ema is not None:
            if (path / EMA_UNET_DIR).is_dir():
                read_checkpoint_file(path / EMA_UNET_DIR / "diffusion_pytorch_model.safetensors",
                                     lambda p: ema.load_pretrained(p.parent, self.acc.device))
            else:
                log.warning("%s has no unet_ema/: the EMA restarts from the current weights", path)
        self._restore_rng(path, state, seed)
        return state
