"""`TypedConfig`: the one base of scr-ft's config dataclasses, and the command-line flags made from them.

A config is a dataclass whose fields are declared with `config_field` (type, default, help). The
base gives every one of them the same file and data round trip, read through `parse.py`'s checks
(every problem named, with the file):

    cfg = TrainConfig.from_dict(values, source="run.json")   # typed, unknown keys refused
    cfg.to_dict(); cfg.save("cfg.json"); TrainConfig.load("cfg.yaml")
    cfg.validate()   # raises one ConfigError listing `cfg.problems()`

and `add_arguments(parser)` / `given(args)`: one flag per field (`max_steps` -> `--max-steps`, its
help the field's help), so a command line, a YAML file and `KEY=VALUE` overrides speak the same
names. A flag that is not given is not set on the namespace (`given` returns only what the user
typed), which lets each command layer flags over files and protocols in its own precedence.

Field metadata read here (all optional): `choices`; `flag` (the flag's name when it differs from the
field's, e.g. DemoConfig.per_task is `--demos-per-task`); `aliases` (older flag names, still accepted);
`cli` (a `str -> value` parser, e.g. `--seeds 3` -> (0, 1, 2)); `metavar`; `cli=False` keeps a field
off the command line (a mapping, or a value only code sets).
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, ClassVar

from ..errors import ConfigError
from .parse import config_to_dict, load_config_file, parse_config, save_config, with_overrides

# `from_dict`'s name for data that came from no file (a dict built in code, flags)
_DEFAULT_SOURCE = "config"


class TypedConfig:
    """Base of the config dataclasses (subclasses are `@dataclass`es of `config_field`s).

    `config_name` names the config in errors when no file does ("train config"); `renamed_keys`
    ({old: new}) keeps old spellings readable, with a warning.
    """

    config_name: ClassVar[str] = _DEFAULT_SOURCE
    renamed_keys: ClassVar[dict[str, str]] = {}

    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str | None = None) -> typing.Self:
        """Typed from plain data (a YAML/JSON mapping, a run's saved config).

        Raises:
            ConfigError: (a ValueError) every unknown, missing or mistyped key, each named with `source`.
        """
        return parse_config(cls, values, source or cls.config_name)

    @classmethod
    def load(cls, path: str | Path | None = None, overrides: list[str] | None = None) -> typing.Self:
        """A YAML or JSON file of this config's fields (read with every config file's checks: size,
        UTF-8, safe YAML), then `key=value` overrides; no file: the defaults and the overrides. The one
        loader of a config file (TrainConfig: `--config`, and `--from-config`, the JSON its ranks get).

        Raises:
            ConfigError: missing file, bad syntax, unknown or mistyped keys, each named with the file.
        """
        source = str(path) if path else cls.config_name
        return cls.from_dict(with_overrides(load_config_file(path) if path else {}, overrides, source), source=source)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON data (tuples as lists); `from_dict` reads it back."""
        return config_to_dict(self)

    def save(self, path: str | Path) -> Path:
        """This config as indented JSON (`load` reads it back)."""
        return save_config(self, path)

    def problems(self) -> list[str]:
        """Every problem of the values, one line each naming the field (none: valid)."""
        return []

    def validate(self) -> None:
        """Collect every problem and raise once; changes nothing.

        Raises:
            ConfigError: (a ValueError) naming every bad field.
        """
        problems = self.problems()
        if problems:
            raise ConfigError(self.config_name, problems)

    @classmethod
    def cli_fields(cls) -> list[dataclasses.Field]:
        return [f for f in dataclasses.fields(cls) if f.init and f.metadata.get("cli", True) is not False]

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser, only: Iterable[str] | None = None,
                      help_of: Callable[[dataclasses.Field, str], str] | None = None) -> None:
        """One flag per field (or per field named in `only`), default unset.

        `help_of(field, help)` rewrites a help text (e.g. to name a suite's own defaults); by default
        the field's help and default. Booleans get `--x/--no-x`; `X | None` fields read none/null.
        """
        hints = typing.get_type_hints(cls)
        wanted = None if only is None else set(only)
        for f in cls.cli_fields():
            if wanted is not None and f.name not in wanted:
                continue
            text = f.metadata.get("help", "")
            if help_of:
                text = help_of(f, text)
            elif "default" not in text:  # a help that explains its default says it better than the value
                text = f"{text} (default: {_default_text(f)})"
            names = [f.metadata.get("flag") or "--" + f.name.replace("_", "-"), *f.metadata.get("aliases", ())]
            kind, optional = _base_type(hints[f.name])
            convert = f.metadata.get("cli")
            if kind is bool and convert is None:
                parser.add_argument(*names, dest=f.name, action=argparse.BooleanOptionalAction,
                                    default=argparse.SUPPRESS, help=text)
                continue
            if convert is None and (typing.get_origin(kind) is tuple or kind is tuple):
                convert = _comma_list(kind)  # '' is the empty list, not "unset"
            elif convert is None:
                convert = _or_none(kind) if optional else kind
            choices = f.metadata.get("choices")
            # a choice that holds a comma (tensorboard,wandb) would blur a comma-joined list
            sep = "|" if choices and any("," in c for c in choices) else ","
            metavar = f.metadata.get("metavar") or (
                "{" + sep.join(choices) + "}" if choices else names[0].lstrip("-").replace("-", "_").upper())
            parser.add_argument(*names, dest=f.name, type=convert, default=argparse.SUPPRESS, help=text,
                                choices=choices, metavar=metavar)

    @classmethod
    def given(cls, args: argparse.Namespace) -> dict[str, Any]:
        """{field: value} of the flags `add_arguments` made that the command line set."""
        return {f.name: getattr(args, f.name) for f in cls.cli_fields() if hasattr(args, f.name)}


def _base_type(hint: Any) -> tuple[Any, bool]:
    """(the type without None, whether None is allowed) of a field's annotation."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        return (rest[0] if len(rest) == 1 else hint), type(None) in args
    return hint, False


def _or_none(convert: Callable[[str], Any]) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        return None if text.lower() in ("none", "null", "") else convert(text)

    parse.__name__ = getattr(convert, "__name__", "value")  # argparse names the type in its errors
    return parse


def _comma_list(hint: Any) -> Callable[[str], tuple]:
    """`a,b` -> ("a", "b") (items of the tuple's type); '' -> ()."""
    item = next(iter(typing.get_args(hint)), str)
    item = str if item is Ellipsis else item

    def parse(text: str) -> tuple:
        return tuple(item(x.strip()) for x in text.split(",") if x.strip())

    parse.__name__ = "comma list"
    return parse


def _default_text(f: dataclasses.Field) -> str:
    value = f.default if f.default is not dataclasses.MISSING else (
        f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value) or "none"
    return str(value)
