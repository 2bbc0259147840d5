"""A source lists its clips (cheap, no media opened) and reads the frames a sampler chooses."""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from typing import Any

from .. import fs
from ..config.recipe import SourceConfig
from ..errors import ClipError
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
        return json.loads(fs.read_bytes(path).decode("utf-8"))
    except FileNotFoundError as e:
        raise SourceError(f"{path}: missing; {when_missing}") from e
    except OSError as e:
        raise SourceError(f"{path}: {e.strerror}") from e
    except fs.RemoteReadError as e:  # the store kept failing: the build cannot plan without it
        raise SourceError(str(e)) from e
    except json.JSONDecodeError as e:
        raise SourceError(f"{path}: not valid JSON ({e})") from e
    except UnicodeDecodeError as e:
        raise SourceError(f"{path}: byte {e.start}: not UTF-8 text ({e.reason})") from e


def clip_path(root: str, rel: str, where: str = "") -> str:
    """`root/rel` for a path a source took from its data (an annotation, a label file, metadata, a
    folder listing that may hold symlinks), checked before anything is opened there: `fs.inside`
    (the one rule), its refusal turned into the clip's failure.

    Raises ClipError("path_escape") when `rel` is absolute or, once `..` and every symlink are
    resolved, lands outside `root` (itself resolved, so a root reached through a link is fine):
    a clip must never read, nor its row record, a file outside the folder the recipe names.
    Symlinks that stay inside the root are followed as usual. `where` (a CSV line, a clip id)
    starts the detail.
    """
    prefix = f"{where}: " if where else ""
    if "\0" in rel:  # no file has such a name (and os calls raise ValueError on it)
        raise ClipError("malformed_row", f"{prefix}path {rel!r} holds a NUL byte")
    try:
        return fs.inside(root, rel)
    except fs.PathEscape as e:
        if fs.is_remote(root):
            raise ClipError("path_escape", f"{prefix}{rel} leads outside the source root {root}") from e
        local = fs.local_path(root)
        target = rel if os.path.isabs(rel) else os.path.realpath(os.path.join(local, rel))
        raise ClipError("path_escape", f"{prefix}{rel} leads to {target}, outside the source root "
                                       f"{os.path.realpath(local)}") from e
    except (OSError, RuntimeError) as e:  # a symlink loop: nothing there can be read
        raise ClipError("missing_media", f"{prefix}{os.path.join(fs.local_path(root), rel)}: {e}") from e


def _is_dir(entry: os.DirEntry) -> bool:
    try:
        return entry.is_dir()
    except OSError:  # a symlink loop: listed as a file, as os.walk does
        return False


def walk_inside(root: str, keep: fs.Keep | None = None, whole: Callable[[str], bool] | None = None
                ) -> Iterator[tuple[str, list[str] | None, list[str]]]:
    """`os.walk(root)` top-down in sorted order that also enters linked folders, as long as their
    target stays inside `root`; the caller may prune `dirnames` in place as with os.walk, or name
    the folders to enter with `keep(folder, dirnames, filenames)` (see fs.walk: a remote walk then
    lists only those, and lists them concurrently; `whole(folder)`: a remote walk lists that
    folder's tree in one flat listing).

    A linked folder that leads outside is yielded as `(its path, None, [])` and not entered (the
    caller reports it, e.g. as a `path_escape` clip); a link back to a folder being walked (a
    loop) is not entered again. `dirnames` includes linked folders, `filenames` linked files.
    """
    if fs.is_remote(root):  # no links there to follow or refuse
        yield from fs.walk(root, keep, whole)
        return
    root = fs.local_path(root)
    real_root = os.path.realpath(root)

    def visit(path: str, ancestors: tuple[str, ...]) -> Iterator[tuple[str, list[str] | None, list[str]]]:
        try:
            with os.scandir(path) as it:
                entries = sorted(it, key=lambda e: e.name)
        except OSError:
            return  # unreadable, as os.walk: what is in it is not listed
        kinds = {e.name: _is_dir(e) for e in entries}
        dirnames = [name for name, is_dir in kinds.items() if is_dir]
        filenames = [name for name, is_dir in kinds.items() if not is_dir]
        links = {e.name for e in entries if e.is_symlink()}
        enter = dirnames if keep is None else keep(path, list(dirnames), list(filenames))
        yield path, dirnames, filenames
        for name in (dirnames if keep is None else [d for d in dirnames if d in enter]):
            sub = os.path.join(path, name)
            # a plain folder inside the root stays inside: only links need the rule (fs.inside)
            if name in links:
                try:
                    real = fs.inside(real_root, os.path.relpath(sub, root), real=True)
                except (fs.PathEscape, OSError, RuntimeError):
                    yield sub, None, []
                    continue
            else:
                real = os.path.join(ancestors[-1], name)
            if real not in ancestors:
                yield from visit(sub, (*ancestors, real))

    yield from visit(root, (real_root,))


# kind -> its Source class, filled by the class keywords of each Source subclass (see Source)
REGISTERED: dict[str, type[Source]] = {}


class Source:
    """A recipe kind's reader. A subclass declares the kind in one line, with its config and the terms
    its publisher states:

        class EpicKitchensSource(Source, config=EpicKitchensConfig, dataset="EPIC-KITCHENS-100",
                                 license="CC-BY-NC-4.0"):

    `dataset`: the name rows carry when the recipe names none; `license`: an SPDX id or LicenseRef-<name>
    (scr_ft/licenses.py), None where the data is the user's own (its terms are theirs to state)."""

    kind: str = ""  # the config's recipe kind
    config: type[SourceConfig] = SourceConfig
    default_dataset: str = ""
    default_license: str | None = None
    # When set (the recipe's image_size), a source may return frames already centre-cropped and
    # resized to this square, where doing it before colour conversion is cheaper (video frames).
    output_size: int | None = None

    def __init_subclass__(cls, config: type[SourceConfig] | None = None, dataset: str = "",
                          license: str | None = None, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if config is None:
            return  # a shared base of several kinds
        kind = config.kind_name
        if not kind:
            raise TypeError(f"{cls.__name__}: {config.__name__} declares no recipe kind (class ...(SourceConfig, kind=...))")
        if kind in REGISTERED:
            raise TypeError(f"source kind {kind!r} has two Source classes: {REGISTERED[kind].__name__} and {cls.__name__}")
        cls.kind, cls.config, cls.default_dataset, cls.default_license = kind, config, dataset or kind, license
        REGISTERED[kind] = cls

    def __init__(self, cfg: SourceConfig):
        self.cfg = cfg

    _terms: dict[str, str | None] | None = None

    def row_terms(self) -> dict[str, str | None]:
        """`terms()`, asked once per source."""
        if self._terms is None:
            self._terms = self.terms()
        return self._terms

    def terms(self) -> dict[str, str | None]:
        """`dataset`, `dataset_release` and `license` of every row of this source: what the recipe
        sets, else the kind's published terms (its class keywords). Called before the first clip."""
        return {"dataset": self.cfg.dataset or self.default_dataset, "dataset_release": self.cfg.release,
                "license": self.cfg.license or self.default_license}

    def list_clips(self) -> Iterator[Clip]:
        """Every clip, in a deterministic order (same files -> same order)."""
        raise NotImplementedError

    def plan(self, clips: list[tuple[Clip, ChoosePositions]]) -> None:
        """The clips a shard will read next, in its order, before the first `read_frames`.

        A source that can share decoding across clips (one video, several narrations) plans
        here; `choose` returns the same positions every time it is called.
        """

    def inputs(self, clip: Clip, choose: ChoosePositions) -> list[tuple[str, dict | None, bool]]:
        """The remote files that reading `clip` with `choose` fetches, as (url, its info where the
        plan has it, whether the reader asks for its info), for a build's coordinator to fetch
        ahead while workers decode other shards (fs.fetch_ahead, fs.holding). No request here.
        The default, []: the reader fetches what it needs itself."""
        return []

    def read_frames(self, clip: Clip, choose: ChoosePositions) -> list[Frame]:
        """Open the clip's media, count its frames, decode the chosen positions.

        Raises ClipError (with a reason code) when the media is missing, truncated or corrupt.
        """
        raise NotImplementedError
