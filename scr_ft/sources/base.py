"""A source lists its clips (cheap, no media opened) and reads the frames a sampler chooses."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from typing import Any

from ..config.recipe import SourceConfig
from ..types import Clip, Frame

# Given the clip's frame count, return the 0-based positions to read (see sampling.window).
ChoosePositions = Callable[[int], list[int]]


class SourceError(ValueError):
    """The source's annotations cannot be read at all (wrong columns, not JSON...): fails the build early."""

    exit_code = 2  # bad input (scr_ft.errors.EXIT_BAD_INPUT)


def read_json(path: str, when_missing: str) -> Any:
    """A source's JSON metadata file. Raises: SourceError naming the file (`when_missing` says what
    a missing one means)."""
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError as e:
        raise SourceError(f"{path}: missing; {when_missing}") from e
    except OSError as e:
        raise SourceError(f"{path}: {e.strerror}") from e
    except json.JSONDecodeError as e:
        raise SourceError(f"{path}: not valid JSON ({e})") from e
    except UnicodeDecodeError as e:
        raise SourceError(f"{path}: byte {e.start}: not UTF-8 text ({e.reason})") from e


class Source:
    kind: str = ""
    # When set (the recipe's image_size), a source may return frames already centre-cropped and
    # resized to this square, where doing it before colour conversion is cheaper (video frames).
    output_size: int | None = None

    def __init__(self, cfg: SourceConfig):
        self.cfg = cfg

    def list_clips(self) -> Iterator[Clip]:
        """Every clip, in a deterministic order (same files -> same order)."""
        raise NotImplementedError

    def plan(self, clips: list[tuple[Clip, ChoosePositions]]) -> None:
        """The clips a shard will read next, in its order, before the first `read_frames`.

        A source that can share decoding across clips (one video, several narrations) plans
        here; `choose` returns the same positions every time it is called.
        """

    def read_frames(self, clip: Clip, choose: ChoosePositions) -> list[Frame]:
        """Open the clip's media, count its frames, decode the chosen positions.

        Raises ClipError (with a reason code) when the media is missing, truncated or corrupt.
        """
        raise NotImplementedError
