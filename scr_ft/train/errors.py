"""Training errors with messages that say what to do (`exit_code`: see scr_ft.errors.EXIT_*)."""

from ..errors import EXIT_BAD_INPUT, EXIT_DIVERGED, EXIT_INTERNAL


class LaunchError(RuntimeError):
    """The processes that started do not match what was asked for (a launcher trap, no GPU)."""

    exit_code = EXIT_BAD_INPUT


class TrainingDiverged(RuntimeError):
    """The loss became NaN/inf; the run stopped before applying that step."""

    exit_code = EXIT_DIVERGED


class ReplicaMismatch(RuntimeError):
    """DDP ranks hold different weights at a checkpoint: they did not train as one group."""

    exit_code = EXIT_BAD_INPUT  # a launch that did not form one group


class CheckpointError(RuntimeError):
    """A checkpoint file is damaged (sha256 differs from COMPLETE.json) or cannot be deserialised."""

    exit_code = EXIT_BAD_INPUT


class TrainingOutOfMemory(RuntimeError):
    """CUDA ran out of memory at micro-batch 1, or after the first steps: nothing left to back off to."""

    exit_code = EXIT_INTERNAL
