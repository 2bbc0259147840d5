"""build-dataset: plan clips, run shard tasks on an executor, write the summary."""

from .build import BuildError, build_dataset, merge_manifests, plan_clips

__all__ = ["BuildError", "build_dataset", "merge_manifests", "plan_clips"]
