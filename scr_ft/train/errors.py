"""Training errors with messages that say what to do."""


class LaunchError(RuntimeError):
    """The processes that started do not match what was asked for (a launcher trap, no GPU)."""


class TrainingDiverged(RuntimeError):
    """The loss became NaN/inf; the run stopped before applying that step."""


class ReplicaMismatch(RuntimeError):
    """DDP ranks hold different weights at a checkpoint: they did not train as one group."""
