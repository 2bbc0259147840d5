"""Executors run shard tasks; the pipeline does not care which one. Each owns its engine, its
workers and which shards are its job's (`job_index`/`num_jobs`, any executor):

- `LocalExecutor`: worker processes on this machine (a watchdog per clip).
- `RayExecutor`: one Ray task per shard, on a cluster or a local one (optional extra `ray`).
- `SlurmExecutor`: one task of a SLURM job array builds its slice with local workers, the slice
  read from SLURM_ARRAY_TASK_ID/COUNT; then `scr-ft merge-manifests` writes the summary. With
  `per_index` (the probe's units) an array task runs the one task its SLURM_ARRAY_TASK_ID names.

A new executor is a subclass of `Executor` in its own module here, plus a line in `make_executor`.
"""

from .base import Executor, ExecutorError, ShardFailure, ShardWork, Task
from .local import LocalExecutor
from .ray import RayExecutor  # imports Ray only when it runs
from .slurm import SlurmExecutor

EXECUTORS = ("local", "ray", "slurm")


def make_executor(name: str, workers: int = 1, clip_timeout_s: float | None = None,
                  ray_address: str | None = None, job_index: int | None = None,
                  num_jobs: int | None = None, per_index: bool = False) -> Executor:
    """The executor `--executor NAME` names, from the command's flags. `per_index`: a SLURM array
    task owns the task of its own SLURM_ARRAY_TASK_ID (the probe's units), not a slice.

    Raises:
        ExecutorError: a bad slice, or `slurm` outside an array task without one.
        ValueError: an unknown name.
    """
    job_slice = {"job_index": job_index, "num_jobs": num_jobs}
    if name == "local":
        return LocalExecutor(workers, clip_timeout_s, **job_slice)
    if name == "slurm":
        return SlurmExecutor(workers, clip_timeout_s, per_index=per_index, **job_slice)
    if name == "ray":
        return RayExecutor(workers, clip_timeout_s, address=ray_address, **job_slice)
    raise ValueError(f"unknown executor {name!r}: one of {', '.join(EXECUTORS)}")


__all__ = ["EXECUTORS", "Executor", "ExecutorError", "LocalExecutor", "RayExecutor", "ShardFailure", "ShardWork",
           "SlurmExecutor", "Task", "make_executor"]
