"""Run shard tasks as Ray tasks: on a cluster (`ray_address`) or a local one started here.

Ray is an optional extra (`pip install scr-ft[ray]`). One shard = one Ray task, which runs the
local executor with a single worker process, so the per-clip watchdog (timeouts, decoder
crashes) is the same code everywhere. Ray retries a task whose process dies; a shard that keeps
failing is reported, and a rerun with --resume retries it.
"""

from __future__ import annotations

from typing import Any

from .base import Executor, ShardFailure, ShardWork, Task
from .local import LocalExecutor

_RETRIES = 2


def _require_ray():
    try:
        import ray
    except ImportError as e:
        raise ImportError("the Ray executor needs Ray: pip install 'scr-ft[ray]'") from e
    return ray


def _run_one(work: ShardWork, task: Task, clip_timeout_s: float) -> dict[str, Any]:
    done: list[dict[str, Any]] = []
    failures = LocalExecutor(workers=1, clip_timeout_s=clip_timeout_s).run(work, [task], on_shard_done=done.append)
    if failures:
        raise RuntimeError(failures[0].error)
    return done[0]


def task_resources(work: ShardWork, ray) -> dict[str, float]:
    """What one task reserves: `work.cpus_per_task` CPUs (default 1) and, where the cluster has GPUs,
    `work.gpus_per_task` (default 0); Ray then sets CUDA_VISIBLE_DEVICES to the task's own GPU."""
    gpus = getattr(work, "gpus_per_task", 0) if ray.cluster_resources().get("GPU", 0) else 0
    return {"num_cpus": getattr(work, "cpus_per_task", 1), "num_gpus": gpus}


class RayExecutor(Executor):
    """`address`: the Ray cluster to join; None starts a local one with `workers` CPUs."""

    name = "ray"

    def __init__(self, workers: int = 1, clip_timeout_s: float | None = None, address: str | None = None,
                 **job_slice: int | None):
        super().__init__(max(1, workers), clip_timeout_s, **job_slice)
        self.address = address

    def _run(self, work: ShardWork, tasks: list[Task], on_clip_done, on_shard_done) -> list[ShardFailure]:
        ray = _require_ray()
        started_here = not ray.is_initialized()
        if started_here:
            # a local cluster sized to --workers unless an address is given
            ray.init(address=self.address, num_cpus=None if self.address else self.workers,
                     include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
        remote = ray.remote(max_retries=_RETRIES, retry_exceptions=True, **task_resources(work, ray))(_run_one)
        timeout = self.timeout_for(work)
        refs = {remote.remote(work, task, timeout): task for task in tasks}
        failures: list[ShardFailure] = []
        try:
            while refs:
                ready, _ = ray.wait(list(refs), num_returns=1)
                task = refs.pop(ready[0])
                try:
                    on_shard_done(ray.get(ready[0]))
                except Exception as e:  # noqa: BLE001 - reported per shard after Ray's retries
                    failures.append(ShardFailure(task.index, f"{type(e).__name__}: {e}"))
                on_clip_done(len(task.clips))
        finally:
            if started_here and self.address is None:
                ray.shutdown()
        return failures
