"""What every executor shares: the task and work protocols, the failure record, the timeout rule.

An executor knows nothing of recipes or manifests. It is handed a `ShardWork` (a picklable
callable that builds one shard; the pipeline defines it) and a list of tasks, and reports which
tasks failed. So the pipeline imports executors, never the other way round.
"""

from __future__ import annotations

import contextlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Sized
from dataclasses import dataclass
from typing import Any, Protocol

from ..errors import EXIT_BAD_INPUT


class Task(Protocol):
    """One shard to build; `forced` is how the watchdog marks the clip that hung or crashed a worker."""

    index: int
    clips: Sized  # one progress unit per clip
    forced: dict[int, tuple[str, str]]  # clip position -> (reason, detail)


class ShardWork(Protocol):
    """Builds one task's shard. Crosses process boundaries by pickling, so it holds plain data only.

    A work may also have `ahead(task) -> task`: what the coordinator can do for a task before a
    worker takes it (the pipeline's fetches the shard's small remote files); the local executor
    runs it for the next tasks in line while its workers are busy."""

    clip_timeout_s: float  # the default watchdog limit (the recipe's)

    def prepare(self) -> None:
        """Per-process setup (e.g. parse the recipe), done once before the first task."""

    def __call__(self, task: Task, on_clip: Callable[[int], None] | None = None) -> dict[str, Any]:
        """Build the shard and return its stats; `on_clip(position)` is called before each clip."""


@dataclass
class ShardFailure:
    index: int
    error: str


def _ignore(_: Any) -> None:
    return None


class ExecutorError(ValueError):
    """A bad executor setting (a slice out of range, no SLURM array task to read): bad input."""

    exit_code = EXIT_BAD_INPUT


class Executor(ABC):
    """Runs `work` over `tasks` with `workers` processes; a clip silent for `clip_timeout_s`
    (default: the work's own limit) is recorded as failed and its shard redone.

    An executor also owns which shards are its job's: with `job_index`/`num_jobs` it is one of
    `num_jobs` jobs sharing a build, and owns shard j when j % num_jobs == job_index (a merge
    then writes the summary); without, every shard.

    Raises:
        ExecutorError: a bad slice. ValueError: workers < 0.
    """

    name = "executor"  # as `--executor` spells it

    def __init__(self, workers: int = 1, clip_timeout_s: float | None = None, *, job_index: int | None = None,
                 num_jobs: int | None = None):
        if workers < 0:
            raise ValueError(f"workers must be >= 0, got {workers}")
        if (job_index is None) != (num_jobs is None):
            raise ExecutorError("--shard-index and --num-shards go together")
        if num_jobs is not None and not (num_jobs >= 1 and 0 <= job_index < num_jobs):
            raise ExecutorError(f"--shard-index {job_index} must be in [0, --num-shards {num_jobs})")
        self.workers = workers
        self.clip_timeout_s = clip_timeout_s
        self.job_index, self.num_jobs = job_index, num_jobs

    @property
    def sliced(self) -> bool:
        """One job of several: it builds its shards only, `scr-ft merge-manifests` finishes."""
        return self.num_jobs is not None

    def owns(self, shard: int) -> bool:
        return not self.sliced or shard % self.num_jobs == self.job_index

    def describe(self) -> str:
        scope = f", job {self.job_index} of {self.num_jobs}" if self.sliced else ""
        return f"{self.name}, {self.workers} worker(s){scope}"

    def timeout_for(self, work: ShardWork) -> float:
        return self.clip_timeout_s or work.clip_timeout_s

    def starting(self, work: ShardWork) -> contextlib.AbstractContextManager:
        """Inside, `run(work, ...)` may find its workers started: a caller enters it before it
        plans, so workers import and `prepare` meanwhile. Executors without workers of their own
        to start ignore it."""
        return contextlib.nullcontext()

    def run(
        self,
        work: ShardWork,
        tasks: list[Task],
        on_clip_done: Callable[[int], None] = _ignore,
        on_shard_done: Callable[[dict[str, Any]], None] = _ignore,
    ) -> list[ShardFailure]:
        """Build every task; return the ones that still failed after retries.

        `on_clip_done(n)` counts n more clips done (for a progress bar); `on_shard_done(stats)` is
        called with each finished shard's stats.
        """
        return self._run(work, tasks, on_clip_done, on_shard_done) if tasks else []

    @abstractmethod
    def _run(self, work: ShardWork, tasks: list[Task], on_clip_done, on_shard_done) -> list[ShardFailure]:
        """`run` for a non-empty task list."""
