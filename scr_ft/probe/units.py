"""Probe units on an executor (`scr-ft probe --executor local|ray|slurm`): the same units, the same rows.

`run_probe` already cuts a probe into units (encoder x task x seed chunk, numbered by `plan_units`)
and writes each finished one to <out>/units/, keyed by everything that shapes its rows. Here each
unit is one executor task: `ProbeUnits` (the task's work, plain data so it pickles to worker
processes and Ray) calls `run_probe(..., only={index})`, which computes that unit alone in its own
process. The results are then merged from the unit files by `run_probe(require_kept=True)`, the
code `--resume` runs, so rows are those of a local probe whatever ran the units.

- local: `workers` processes on this machine, one unit each at a time.
- ray: one Ray task per unit (a GPU each where the cluster has GPUs), then the merge here.
- slurm: the array task runs the unit its SLURM_ARRAY_TASK_ID names (`plan_units` order) and
  merges nothing; `--plan` prints the array size, `--merge` writes the results once all are done
  (jobs/slurm/probe.sbatch). A failed index is rerun alone: `sbatch --array=7`.

Nothing is computed twice: demos are written once (a lock; `--plan` writes them before the
array starts), each encoder x task x camera's demo features are encoded by the first unit that
needs them and read from the cache by the others (a lock per cache file), and with `resume` a
finished unit is kept.

GPU placement where CUDA exists: a unit takes one GPU (Ray reserves it and sets
CUDA_VISIBLE_DEVICES; local workers take GPU index % count), and its envs render with EGL on the
same device (MUJOCO_EGL_DEVICE_ID). Without CUDA, nothing of this runs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import EXIT_INTERNAL
from ..executors import Executor, ExecutorError
from .config import ProbeConfig
from .features import EncoderSpec
from .report import ProbeResult
from .run import UnitPlan, ensure_demos, plan_units, run_probe

NO_TIMEOUT = float("inf")  # a unit runs for minutes to hours and sends no heartbeat on the way


class UnitsFailed(RuntimeError):
    """Units that failed after the executor's retries; the finished ones are kept on disk."""

    exit_code = EXIT_INTERNAL  # one message naming each unit and its error, not a traceback


@dataclass
class UnitTask:
    """The executor's view of one unit: `index` in `plan_units` order, one progress step."""

    index: int
    clips: tuple[int, ...] = (0,)
    forced: dict[int, tuple[str, str]] = field(default_factory=dict)  # set when the unit crashed its worker


@dataclass
class ProbeUnits:
    """The executor's work: run one unit of this probe (config as a dict, specs as plain dataclasses)."""

    config: dict[str, Any]
    specs: list[EncoderSpec]
    seeds: dict[str, tuple[int, ...]]
    resume: bool
    clip_timeout_s: float = NO_TIMEOUT
    spawns_processes: bool = True  # the unit's env workers: the local executor starts it non-daemonic
    gpus_per_task: int = 1  # Ray reserves one where the cluster has GPUs

    def prepare(self) -> None:
        from .envs.kitchen import offscreen_gl

        offscreen_gl()

    def __call__(self, task: UnitTask, on_clip=None) -> dict[str, Any]:
        if task.forced:  # the worker died inside this unit (a crash, the OOM killer): reported, not looped
            reason, detail = next(iter(task.forced.values()))
            raise RuntimeError(f"unit {task.index}: {reason}: {detail}")
        if on_clip is not None:
            on_clip(0)
        place_on_gpu(task.index)
        cfg = ProbeConfig.from_dict(self.config)
        run_probe(self.specs, cfg, progress=False, resume=self.resume, seeds=self.seeds, only={task.index})
        return {"unit": task.index}


def place_on_gpu(index: int) -> int | None:
    """One GPU for unit `index` where CUDA exists (`index % visible GPUs`: under Ray or SLURM the task
    sees its own GPU alone), and EGL rendering on that GPU; the CUDA device chosen, or None."""
    import torch

    if not torch.cuda.is_available():
        return None
    device = index % torch.cuda.device_count()
    torch.cuda.set_device(device)  # the config's "cuda" then means this GPU: the unit's key is unchanged
    visible = os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",")
    physical = visible[device] if device < len(visible) and visible[device].strip().isdigit() else str(device)
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ["MUJOCO_EGL_DEVICE_ID"] = physical.strip()  # EGL counts the machine's GPUs, not the visible ones
    return device


def probe_on_executor(executor: Executor, encoders, cfg: ProbeConfig, resume: bool = False,
                      seeds: dict[str, tuple[int, ...]] | None = None, progress: bool = True) -> ProbeResult | None:
    """Run every unit the executor owns as a task, then merge (local, ray); a SLURM array task runs its
    own unit and returns None (`merge_units` writes the results once every index has run).

    Raises:
        ExecutorError: a SLURM array index outside the plan.
        UnitsFailed: units that still failed after the executor's retries (rerun them with resume).
    """
    specs = [EncoderSpec(kind="scr", path=str(encoders))] if isinstance(encoders, (str, Path)) else list(encoders)
    cfg = cfg.resolve()
    seeds = seeds or {}
    plan = plan_units(specs, cfg, seeds)
    array_index = getattr(executor, "array_index", None)
    if array_index is not None and array_index >= len(plan):
        raise ExecutorError(f"SLURM_ARRAY_TASK_ID {array_index}: the probe plans {len(plan)} unit(s), array indices "
                            f"0-{len(plan) - 1} (scr-ft probe ... --plan prints them)")
    ensure_demos(cfg, progress)  # once, before the units start
    tasks = [UnitTask(u.index) for u in plan if executor.owns(u.index)]
    work = ProbeUnits(cfg.to_dict(), specs, seeds, resume)
    if progress:
        print(f"probe units: {len(tasks)} of {len(plan)} on {executor.describe()}", flush=True)
    failures = executor.run(work, tasks, on_shard_done=_report(plan, progress))
    if failures:
        lines = [f"  unit {f.index} ({_describe(plan[f.index])}): {f.error.strip().splitlines()[-1]}"
                 for f in sorted(failures, key=lambda f: f.index)]
        raise UnitsFailed(f"{len(failures)} of {len(tasks)} probe unit(s) failed (the others are kept in "
                          f"{cfg.out}/units; rerun with --resume to compute only these):\n" + "\n".join(lines))
    if array_index is not None:
        return None
    return merge_units(specs, cfg, seeds, progress)


def merge_units(encoders, cfg: ProbeConfig, seeds: dict[str, tuple[int, ...]] | None = None,
                progress: bool = True) -> ProbeResult:
    """results.json & co. from the finished units alone, as `--resume` reads them.

    Raises:
        UnitsMissing: units not finished (their indices, to rerun)."""
    return run_probe(encoders, cfg, progress=progress, seeds=seeds, require_kept=True)


def _describe(u: UnitPlan) -> str:
    return f"{u.encoder} {u.task} seeds {list(u.seeds)}"


def _report(plan: list[UnitPlan], progress: bool):
    def done(stats: dict[str, Any]) -> None:
        if progress:
            print(f"  unit {stats['unit']} done: {_describe(plan[stats['unit']])}", flush=True)

    return done
