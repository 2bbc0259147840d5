"""Exceptions that carry enough context for a readable message."""


class RecipeError(ValueError):
    """A recipe or run config is invalid. Lists every problem, each naming the file and key."""

    def __init__(self, source: str, problems: list[str]):
        self.source = source
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"invalid recipe {source}:\n{lines}")


class ClipError(Exception):
    """One clip cannot be sampled. `reason` is a short stable code counted in the summary."""

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


class ClipSkipped(ClipError):
    """A clip excluded by a documented rule (e.g. no language), not an error in the data."""


class ManifestError(ValueError):
    """A manifest folder is missing, incomplete, corrupt or unsafe."""
