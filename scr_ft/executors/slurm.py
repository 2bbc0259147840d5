"""One task of a SLURM job array: its slice of the shards, built with local worker processes.

Array task k of COUNT owns shard j when j % COUNT == k, read from SLURM_ARRAY_TASK_ID,
SLURM_ARRAY_TASK_MIN and SLURM_ARRAY_TASK_COUNT; `scr-ft merge-manifests` writes the summary
once every task is done (jobs/slurm/build_dataset.sbatch runs both).

This executor reads the array variables instead of submitting jobs itself (as submitit or
datatrove's SLURM executor do): the sbatch file stays the one place a cluster's partition,
account and limits are set, a failed task is rerun with plain `sbatch --array=<ids>`, no driver
process has to outlive the submission, and scr-ft needs no further dependency. A submitting
executor can be added beside this one without changing the pipeline.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

from .base import ExecutorError
from .local import LocalExecutor

ARRAY_VARIABLES = ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT")


class SlurmExecutor(LocalExecutor):
    """Local workers on this array task's slice. An explicit `job_index`/`num_jobs` wins over the
    environment (`environ`, default os.environ).

    `per_index=True` (the probe's units): array task ID owns task ID alone, whatever the array's
    size, so `sbatch --array=3,7` reruns exactly tasks 3 and 7 (`array_index`; `owns`).

    Raises:
        ExecutorError: not inside a SLURM array task and no slice given, or a slice out of range.
    """

    name = "slurm"

    def __init__(self, workers: int = 1, clip_timeout_s: float | None = None, *, job_index: int | None = None,
                 num_jobs: int | None = None, environ: Mapping[str, str] | None = None, per_index: bool = False):
        env = os.environ if environ is None else environ
        self.array_index: int | None = None
        if per_index:
            self.array_index = job_index if job_index is not None else array_task_id(env)
            job_index = num_jobs = None
        elif job_index is None and num_jobs is None:
            job_index, num_jobs = array_task_slice(env)
        super().__init__(workers, clip_timeout_s, job_index=job_index, num_jobs=num_jobs)

    def owns(self, shard: int) -> bool:
        return shard == self.array_index if self.array_index is not None else super().owns(shard)

    def describe(self) -> str:
        if self.array_index is None:
            return super().describe()
        return f"{self.name}, {self.workers} worker(s), array index {self.array_index}"


def array_task_id(env: Mapping[str, str]) -> int:
    """SLURM_ARRAY_TASK_ID as given (not relative to the array's first index).

    Raises:
        ExecutorError: not set, not an integer, or negative.
    """
    text = env.get("SLURM_ARRAY_TASK_ID")
    if text is None:
        raise ExecutorError("--executor slurm needs a SLURM array task (SLURM_ARRAY_TASK_ID not set); "
                            "see jobs/slurm/probe.sbatch")
    try:
        index = int(text)
    except ValueError:
        raise ExecutorError(f"--executor slurm: SLURM_ARRAY_TASK_ID {text!r} is not an integer") from None
    if index < 0:
        raise ExecutorError(f"--executor slurm: SLURM_ARRAY_TASK_ID {index} is negative")
    return index


def array_task_slice(env: Mapping[str, str]) -> tuple[int, int]:
    """(index from 0, count) of this SLURM array task."""
    missing = [name for name in ARRAY_VARIABLES if name not in env]
    if missing:
        raise ExecutorError(f"--executor slurm needs a SLURM array task ({', '.join(missing)} not set) or "
                            "--shard-index/--num-shards; see jobs/slurm/build_dataset.sbatch")
    try:
        first = int(env.get("SLURM_ARRAY_TASK_MIN", "0"))
        return int(env["SLURM_ARRAY_TASK_ID"]) - first, int(env["SLURM_ARRAY_TASK_COUNT"])
    except ValueError as e:
        raise ExecutorError(f"--executor slurm: SLURM_ARRAY_TASK_* is not an integer ({e})") from e
