"""Executors run shard tasks; the pipeline does not care which one."""

from .local import LocalExecutor, ShardFailure

__all__ = ["LocalExecutor", "ShardFailure"]
