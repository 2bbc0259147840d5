"""Exceptions that carry enough context for a readable message, and the commands' exit codes."""

from __future__ import annotations

import functools
import reprlib
import sys
from collections.abc import Callable
from typing import Any

# Exit codes of every `scr-ft` command (and of `python -m scr_ft.cli train` on each rank).
EXIT_OK = 0
EXIT_INTERNAL = 1  # a bug or an unexpected failure: Python's traceback says where
EXIT_BAD_INPUT = 2  # bad flags, config, data or files (including a failed checksum check)
EXIT_DIVERGED = 3  # a training run stopped because its loss became NaN/inf


def fail(message: object, code: int = EXIT_BAD_INPUT) -> int:
    """Print `error: message` on stderr; return the exit code (default: bad input)."""
    print(f"error: {message}", file=sys.stderr)
    return code


def run_command(func: Callable[[Any], int], args: Any) -> int:
    """`func(args)`, where an exception whose class sets `exit_code` (ConfigError, ManifestError,
    LockHeld, the build, source, export and launch errors: 2; TrainingDiverged: 3), a missing file
    or a missing optional extra (ImportError naming it: 2) becomes one stderr line and that code.
    Any other exception keeps its traceback: exit code 1, an internal error."""
    try:
        return func(args)
    except (FileNotFoundError, ImportError) as e:
        return fail(e)
    except Exception as e:
        code = getattr(type(e), "exit_code", None)
        if code is None:
            raise
        return fail(e, code)


def reported(func: Callable[[Any], int]) -> Callable[[Any], int]:
    """`func` run through `run_command`: what each subcommand's `func` is, so that calling it
    directly (tests, each rank of a launcher) gives the same exit codes as `scr-ft`."""
    @functools.wraps(func)  # keeps its name and module (what `scr-ft --help` wiring tests look at)
    def command(args: Any) -> int:
        return run_command(func, args)

    return command


_QUOTE = reprlib.Repr()
_QUOTE.maxlevel, _QUOTE.maxlist, _QUOTE.maxtuple, _QUOTE.maxdict, _QUOTE.maxset = 2, 4, 4, 4, 4
_QUOTE.maxstring = _QUOTE.maxother = _QUOTE.maxlong = 80
QUOTE_MAX_CHARS = 160


def quote_value(value: Any) -> str:
    """`repr(value)` for an error message, bounded: a huge or deeply nested value (a YAML file can
    hold one) would otherwise make the message, and the work of building it, as large as the value."""
    text = _QUOTE.repr(value)  # reprlib stops at the limits instead of rendering everything first
    return text if len(text) <= QUOTE_MAX_CHARS else text[: QUOTE_MAX_CHARS - 3] + "..."


class ConfigError(ValueError):
    """A config (recipe, train, encoder or probe config) is invalid.

    Lists every problem, each naming the key; `source` names the file, or the config's kind
    ("train config") when it came from flags or code.
    """

    what = ""  # a word before `source` in the message
    exit_code = EXIT_BAD_INPUT

    def __init__(self, source: str, problems: list[str]):
        self.source = source
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"invalid {self.what + ' ' if self.what else ''}{source}:\n{lines}")


class RecipeError(ConfigError):
    """A data recipe is invalid (`except ConfigError` catches it with the other configs)."""

    what = "recipe"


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

    exit_code = EXIT_BAD_INPUT


class ExportError(RuntimeError):
    """The export could not be written or failed its reload check; nothing the user had was touched.
    Here, not in export/, because the card (export/card.py) raises it too: export.py imports the card."""

    exit_code = EXIT_BAD_INPUT
