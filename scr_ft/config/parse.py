"""Typed configs from YAML/JSON: dataclass fields, checked with messages that name the key and file.

One mechanism serves every config (`DataRecipe`, `TrainConfig`, `EncoderConfig`, `ProbeConfig`):
`config_field` declares a field with its help text (recipe classes comment theirs instead),
`parse_config` builds the dataclass from plain data and raises one `ConfigError` listing every
problem (so a user fixes a file in one pass), `load_config_file` reads YAML or JSON,
`config_to_dict`/`save_config` write what `parse_config` reads back, `apply_overrides` applies
`a.b=value` / `sources.0.max_clips=10` edits and `parse_args` takes them anywhere on a command line.

One spelling per idea across stages: `image_size` is the side of stored or rendered images
(recipes, probe demos, ProbeConfig), `resolution` the side a model sees (TrainConfig,
EncoderConfig; ProbeConfig's `encoder_resolution` overrides the encoder's); `learning_rate`
(TrainConfig, ProbeConfig); a singular name holds one value (`camera: images0`), a plural a list
(`cameras: [...]`). An old spelling stays readable through a class's `renamed_keys` (with a warning).

Why our own module rather than draccus (lerobot's), dacite or pydantic: none of them is a
dependency of the base install (the data stage needs only numpy/pyarrow/yaml/opencv); dacite stops at
the first bad field, while a recipe should list every problem at once, each with file and key; PyYAML
reads `1e-4` as a string (YAML 1.1), which we accept as a float; and the configs stay plain
dataclasses that run.json and scr_encoder.json serialise with `dataclasses.asdict`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import types
import typing
import warnings
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import yaml

from ..errors import ConfigError, quote_value
from ..fs import write_json_atomic

_YAML11_FLOAT = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+$")
_OVERRIDE = re.compile(r"^[A-Za-z_][\w.]*=")  # a.b=value, sources.0.max_clips=5
# The largest config file read. Recipes and configs are a few KB; a bigger file is not one, and
# reading it whole (then building its objects) is what a cap keeps bounded.
MAX_CONFIG_BYTES = 4 * 2**20


class _NoAliasLoader(yaml.SafeLoader):
    """safe_load without anchors/aliases: nine nested aliases of ten ("billion laughs") load as a
    small graph but expand to 10^9 items in anything that walks it (a message quoting the value, the
    recipe's JSON hash). No scr-ft config needs them, so an alias is refused where it appears."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.composer.ComposerError(None, None, f"alias *{event.anchor}: YAML aliases are not "
                                              "accepted in scr-ft configs; write the value out", event.start_mark)
        return super().compose_node(parent, index)


def load_yaml(text: str) -> Any:
    """`yaml.safe_load(text)` with aliases refused (see `_NoAliasLoader`). Raises yaml.YAMLError."""
    loader = _NoAliasLoader(text)
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()


def read_config_data(path: str | Path, error: type[ConfigError] = ConfigError) -> Any:
    """The data a YAML (safe, no aliases) or JSON (`.json`) config file holds: what every scr-ft
    config file is read through.

    Raises:
        ConfigError: (or `error`) a missing, unreadable, oversized, non-UTF-8 or unparsable file.
    """
    path = Path(path)
    if not path.is_file():
        raise error(str(path), ["file not found"])
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as e:
        raise error(str(path), [f"cannot read: {e.strerror or e}"]) from e
    if len(raw) > MAX_CONFIG_BYTES:
        raise error(str(path), [f"larger than {MAX_CONFIG_BYTES // 2**20} MiB: not a config file"])
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        problem = f"not UTF-8 text (byte {e.start}: {raw[e.start:e.start + 1]!r}); is it a binary file?"
        raise error(str(path), [problem]) from e
    kind = "JSON" if path.suffix == ".json" else "YAML"
    try:
        return json.loads(text) if kind == "JSON" else load_yaml(text)
    except (yaml.YAMLError, json.JSONDecodeError) as e:
        raise error(str(path), [f"not valid {kind}: {_parse_problem(e)}"]) from e


def _parse_problem(e: Exception) -> str:
    """One line for a YAML/JSON parse error: where, then what (PyYAML's own text spans lines and
    quotes the source)."""
    mark = getattr(e, "problem_mark", None)
    if isinstance(e, yaml.MarkedYAMLError) and mark is not None:
        text = f"line {mark.line + 1}, column {mark.column + 1}: {e.problem}"
    else:
        text = " ".join(str(e).split())
    return text if len(text) <= 300 else text[:297] + "..."


def config_field(default: Any = dataclasses.MISSING, help: str = "", **metadata: Any) -> Any:
    """A dataclass field whose `help` is its documentation and its `--help` text.

    List and dict defaults are copied per instance (a `default_factory`); use tuples for fixed lists.
    """
    meta = {"help": help, **metadata}
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _type_name(tp: Any) -> str:
    if get_origin(tp) is Literal:
        return " | ".join(repr(a) for a in get_args(tp))
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp: Any, key: str, problems: list[str], source: str) -> Any:
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if value is None:
            return None
        if len(args) == 1:
            return _convert(value, args[0], key, problems, source)
        for arg in args:  # e.g. str | list[str]: first that fits without problems
            trial: list[str] = []
            out = _convert(value, arg, key, trial, source)
            if not trial:
                return out
        problems.append(f"{key}: expected {' or '.join(_type_name(a) for a in args)}, got {quote_value(value)}")
        return None
    if origin is Literal:
        if value not in get_args(tp):
            problems.append(f"{key}: must be one of {_type_name(tp)}, got {quote_value(value)}")
        return value
    if origin in (list, tuple):
        # JSON and YAML have lists only: a tuple field reads one back (scr_encoder.json's layers)
        if not isinstance(value, (list, tuple)):
            problems.append(f"{key}: expected a list, got {type(value).__name__}")
            return origin()
        item_tp = get_args(tp)[0] if get_args(tp) else Any
        items = [_convert(v, item_tp, f"{key}[{i}]", problems, source) for i, v in enumerate(value)]
        return origin(items)
    if origin is dict:
        if not isinstance(value, dict):
            problems.append(f"{key}: expected a mapping, got {type(value).__name__}")
            return {}
        return dict(value)
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, key, problems, source=source)
    if tp is bool:
        if not isinstance(value, bool):
            problems.append(f"{key}: expected true/false, got {quote_value(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            problems.append(f"{key}: expected an integer, got {quote_value(value)}")
        return value
    if tp is float:
        if isinstance(value, str) and _YAML11_FLOAT.match(value.strip()):
            return float(value)  # `1e-4`: YAML 1.1 (PyYAML) reads a float without a dot as a string
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            problems.append(f"{key}: expected a number, got {quote_value(value)}")
            return value
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            problems.append(f"{key}: expected a string, got {quote_value(value)}")
        return value
    return value


def from_dict(cls: type, data: Any, prefix: str, problems: list[str], source: str = "") -> Any:
    """Build dataclass `cls` from `data`; unknown, missing or mistyped keys go to `problems`.

    A class may list old spellings of its keys in `renamed_keys` ({old: new}): they still load,
    with a FutureWarning that names the file and the new key.
    """
    where = f"{prefix}: " if prefix else ""
    if not isinstance(data, dict):
        problems.append(f"{where}expected a mapping, got {type(data).__name__}")
        return None
    data = upgrade_renamed_keys(cls, data, prefix, problems, source)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in data:
        if key not in fields:
            problems.append(f"{_join(prefix, key)}: unknown key (allowed: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = _convert(data[name], hints[name], _join(prefix, name), problems, source)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            problems.append(f"{_join(prefix, name)}: required key is missing")
    try:
        return cls(**kwargs)
    except TypeError:
        return None  # missing required fields: already reported


def upgrade_renamed_keys(cls: type, data: dict, prefix: str, problems: list[str], source: str) -> dict:
    """`data` with the old spellings in `cls.renamed_keys` replaced by the new (a FutureWarning each);
    both spellings of one key given is a problem. Apply it to a user's layer before merging defaults."""
    renamed: dict[str, str] = getattr(cls, "renamed_keys", {})
    if not any(old in data for old in renamed):
        return data
    data = dict(data)
    for old, new in renamed.items():
        if old not in data:
            continue
        value = data.pop(old)
        if new in data:
            problems.append(f"{_join(prefix, old)}: give {new} only ({old} is its old name)")
            continue
        data[new] = value
        warnings.warn(f"{source or cls.__name__}: {_join(prefix, old)} is deprecated, write {_join(prefix, new)}",
                      FutureWarning, stacklevel=4)
    return data


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def parse_config(cls: type, data: Any, source: str) -> Any:
    """`cls` built from plain data (a YAML/JSON mapping), typed field by field.

    Raises:
        ConfigError: every unknown, missing or mistyped key, each named, with `source` (the file).
    """
    problems: list[str] = []
    cfg = from_dict(cls, data, "", problems, source=source)
    if problems:
        raise ConfigError(source, problems)
    return cfg


def load_config_file(path: str | Path) -> dict[str, Any]:
    """The mapping a YAML (safe_load, no aliases) or JSON config file holds.

    Raises:
        ConfigError: missing file, unparsable text, or a top level that is not a mapping.
    """
    data = read_config_data(path)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(str(path), [f"top level must be a mapping of fields, got {type(data).__name__}"])
    return data


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain JSON/YAML data of a config dataclass (tuples become lists); `parse_config` reads it back."""
    def plain(v: Any) -> Any:
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(dataclasses.asdict(cfg))


def save_config(cfg: Any, path: str | Path) -> Path:
    """Write `cfg` as indented JSON (what `load_config_file` + `parse_config` read back)."""
    path = Path(path)
    write_json_atomic(path, config_to_dict(cfg))
    return path


def with_overrides(data: Any, overrides: list[str] | None, source: str,
                   error: type[ConfigError] = ConfigError) -> Any:
    """`data` after `apply_overrides` (a non-mapping `data` is replaced when there are overrides).

    Raises:
        ConfigError: (or `error`) a malformed override, named with `source`.
    """
    if not overrides:
        return data
    try:
        return apply_overrides(data if isinstance(data, dict) else {}, list(overrides))
    except ValueError as e:
        raise error(source, [str(e)]) from e


def split_overrides(extra: list[str]) -> tuple[list[str], list[str]]:
    """Split command-line leftovers into `key=value` overrides and everything else (unknown options)."""
    overrides = [a for a in extra if _OVERRIDE.match(a)]
    return overrides, [a for a in extra if not _OVERRIDE.match(a)]


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply `a.b=value` edits (value parsed as YAML; list items by index: `sources.0.max_clips=5`)."""
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r}: expected key=value")
        dotted, raw = item.split("=", 1)
        try:
            value = load_yaml(raw) if raw else ""
        except yaml.YAMLError as e:
            raise ValueError(f"override {quote_value(item)}: value is not valid YAML ({_parse_problem(e)})") from e
        parts = dotted.split(".")
        node: Any = data
        for i, part in enumerate(parts):
            last = i == len(parts) - 1
            if isinstance(node, list):
                if not part.isdigit() or int(part) >= len(node):
                    raise ValueError(f"override {item!r}: {'.'.join(parts[: i + 1])} is not an index of the list")
                part = int(part)
            elif not isinstance(node, dict):
                raise ValueError(f"override {item!r}: {'.'.join(parts[:i])} is not a mapping")  # noqa: TRY004
            if last:
                node[part] = value
            else:
                if isinstance(node, dict) and part not in node:
                    node[part] = {}
                node = node[part]
    return data


def add_overrides_arg(p: argparse.ArgumentParser, what: str, example: str) -> None:
    """`KEY=VALUE ...`: the one override syntax of every command that reads a config, accepted anywhere
    on the line (`parse_args` collects the ones after options)."""
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                   help=f"edit the {what}, e.g. {example} (value parsed as YAML; anywhere on the line; an "
                        "unknown key is an error)")


def parse_args(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> argparse.Namespace:
    """`parser.parse_args`, with `KEY=VALUE` words after options added to the command's overrides
    (argparse alone takes them only right after the positional arguments)."""
    args, extra = parser.parse_known_args(argv)
    overrides, unknown = split_overrides(extra)
    if unknown:
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    if overrides:
        if not hasattr(args, "overrides"):
            parser.error(f"{' '.join(overrides)}: this command reads no config, so takes no KEY=VALUE overrides")
        args.overrides = [*args.overrides, *overrides]
    return args
