"""Executors run shard tasks; the pipeline does not care which one.

- `local`: worker processes on this machine (a watchdog per clip).
- `ray`: one Ray task per shard, on a cluster or a local one (optional extra `ray`).
- `slurm`: one array task builds its slice of the shards with local workers; the slice is chosen
  by the pipeline (`--shard-index/--num-shards` or SLURM_ARRAY_TASK_ID/COUNT), then
  `scr-ft merge-manifests` writes the summary.
"""

from .base import Executor, ShardFailure, ShardWork, Task
from .local import LocalExecutor

EXECUTORS = ("local", "ray", "slurm")


def make_executor(name: str, workers: int = 1, clip_timeout_s: float | None = None,
                  ray_address: str | None = None) -> Executor:
    if name in ("local", "slurm"):
        return LocalExecutor(workers=workers, clip_timeout_s=clip_timeout_s)
    if name == "ray":
        from .ray import RayExecutor

        return RayExecutor(workers=workers, clip_timeout_s=clip_timeout_s, address=ray_address)
    raise ValueError(f"unknown executor {name!r}: one of {', '.join(EXECUTORS)}")


__all__ = ["EXECUTORS", "Executor", "LocalExecutor", "ShardFailure", "ShardWork", "Task", "make_executor"]
