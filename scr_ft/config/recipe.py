"""`DataRecipe`: what build-dataset samples, typed and validated. Defaults are the paper's settings."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

from .. import fs
from ..errors import RecipeError, quote_value
from ..media.image import DEFAULT_MAX_IMAGE_PIXELS
from ..types import PAPER_IMAGE_SIZE
from .parse import from_dict, read_config_data, with_overrides

# kind -> its config type, in declaration order; filled by the `kind=` keyword of each config below
SOURCE_CONFIGS: dict[str, type[SourceConfig]] = {}


@dataclass(kw_only=True)
class SourceConfig:
    kind: str  # one of SOURCE_CONFIGS: epic_kitchens_100 | ssv2 | bridge_v2 | lerobot | mcap | probe_demos
    media: str  # root folder of the source's media (relative paths: to the recipe file)
    embodiment: str = ""  # caption prefix; default per kind ("Human hand" / "Robot hand")
    max_clips: int | None = None  # a seeded random subset of this many clips (None: all)
    frames_per_clip: int | None = None  # overrides the recipe's frames_per_clip for this source
    caption_template: str | None = None  # overrides the recipe's caption_template
    # provenance written on every row (manifest columns dataset, dataset_release, license); unset:
    # the kind's published terms (its Source class, sources/; LeRobot: the dataset's own metadata)
    dataset: str | None = None  # e.g. EPIC-KITCHENS-100
    release: str | None = None  # the dataset's version or release, e.g. "v2.1" or a download date
    license: str | None = None  # SPDX id (CC-BY-NC-4.0) or LicenseRef-<name> for a dataset's own terms

    default_embodiment: ClassVar[str] = "Human hand"
    path_fields: ClassVar[tuple[str, ...]] = ("media",)
    kind_name: ClassVar[str] = ""  # the recipe `kind` this config is read for (the class keyword `kind`)

    def __init_subclass__(cls, kind: str | None = None, **kwargs: Any) -> None:
        """`class XConfig(SourceConfig, kind="x")` declares the recipe kind "x" (SOURCE_CONFIGS); its
        `Source` class names this config and the kind's published terms (sources/base.py)."""
        super().__init_subclass__(**kwargs)
        if kind is None:
            return  # a shared base of several kinds
        if kind in SOURCE_CONFIGS:
            raise TypeError(f"source kind {kind!r} declared twice: {SOURCE_CONFIGS[kind].__name__} and {cls.__name__}")
        cls.kind_name = kind
        SOURCE_CONFIGS[kind] = cls

    def paths(self) -> list[tuple[str, str]]:
        """(field, path) pairs that must exist, for validation."""
        out = []
        for name in self.path_fields:
            value = getattr(self, name)
            for p in value if isinstance(value, list) else [value]:
                out.append((name, p))
        return out

    def check(self, key: str, problems: list[str]) -> None:
        """Rules between this kind's own fields; appends one message per problem (none by default)."""


@dataclass(kw_only=True)
class EpicKitchensConfig(SourceConfig, kind="epic_kitchens_100"):
    annotations: str | list[str]  # EPIC_100_train.csv (15 columns); a list concatenates files
    frames_from: Literal["auto", "video", "rgb_frames"] = "auto"  # auto: MP4 if present, else frames
    participants: list[str] | None = None  # keep only these participant ids (e.g. [P01, P02])
    path_fields: ClassVar[tuple[str, ...]] = ("media", "annotations")


@dataclass(kw_only=True)
class SSv2Config(SourceConfig, kind="ssv2"):
    annotations: str | list[str]  # labels/train.json: [{id, label, template, placeholders}]
    path_fields: ClassVar[tuple[str, ...]] = ("media", "annotations")


@dataclass(kw_only=True)
class BridgeConfig(SourceConfig, kind="bridge_v2"):
    camera: str = "images0"  # which view folder of each trajectory
    default_embodiment: ClassVar[str] = "Robot hand"


@dataclass(kw_only=True)
class LeRobotConfig(SourceConfig, kind="lerobot"):
    # media: the dataset root, the folder holding meta/info.json (format v3.0 or v2.1)
    repo_id: str | None = None  # the name lerobot is given for the local root (default: the folder name)
    cameras: list[str] | None = None  # video feature keys, one clip per episode and camera (default: first observation.images.*)
    episodes: list[int] | None = None  # keep only these episode indices (default: all)
    default_embodiment: ClassVar[str] = "Robot hand"

    def check(self, key: str, problems: list[str]) -> None:
        if self.cameras is not None and not self.cameras:
            problems.append(f"{key}.cameras: an empty list selects nothing; omit it for the first camera")


@dataclass(kw_only=True)
class McapConfig(SourceConfig, kind="mcap"):
    # media: one .mcap file, or a folder searched recursively for *.mcap (sorted)
    image_topic: str | None = None  # e.g. /camera/color/image_raw/compressed (default: the file's only image topic)
    clips: Literal["file", "windows", "language_topic", "sidecar"] = "file"  # how a recording is cut into clips
    window_s: float = 10.0  # clips: windows - window length; a tail shorter than half a window is dropped
    language_topic: str | None = None  # clips: language_topic - std_msgs/msg/String (or JSON {"data"}) instructions
    sidecar: str = "{stem}.segments.json"  # clips: sidecar - JSON [{start_ns, stop_ns, text}] beside each recording
    text: str | None = None  # clips: file / windows - the caption text of every clip ...
    text_metadata: str | None = None  # ... or "name/key" of an MCAP metadata record that holds it
    allow_truncated: bool = False  # read the readable part of a truncated file (else the clip fails: truncated_mcap)
    default_embodiment: ClassVar[str] = "Robot hand"

    def check(self, key: str, problems: list[str]) -> None:
        if self.clips == "language_topic" and not self.language_topic:
            problems.append(f"{key}.language_topic: required with clips: language_topic (e.g. /instruction)")
        if self.clips in ("file", "windows"):
            given = [k for k in ("text", "text_metadata") if getattr(self, k)]
            if len(given) != 1:
                problems.append(f"{key}: clips: {self.clips} takes its caption from exactly one of text "
                                f"(a fixed string) or text_metadata (name/key of a metadata record), got {given or 'neither'}")
        if self.text_metadata is not None and "/" not in self.text_metadata:
            problems.append(f"{key}.text_metadata: expected name/key, got {quote_value(self.text_metadata)}")
        if isinstance(self.window_s, float) and self.window_s <= 0:
            problems.append(f"{key}.window_s: must be > 0, got {self.window_s}")
        if isinstance(self.sidecar, str):
            try:
                self.sidecar.format(stem="x")
            except (KeyError, IndexError, ValueError) as e:
                problems.append(f"{key}.sidecar: bad name template {quote_value(self.sidecar)} ({quote_value(str(e))}); its one field is {{stem}}")


@dataclass(kw_only=True)
class ProbeDemosConfig(SourceConfig, kind="probe_demos"):
    # media: a `scr-ft probe-demos` folder (demos.json + <task>/episode_*.parquet)
    cameras: list[str] | None = None  # one clip per episode and camera (default: the demos' first camera)
    tasks: list[str] | None = None  # keep only these probe tasks (default: every task in demos.json)
    default_embodiment: ClassVar[str] = "Robot hand"


@dataclass(kw_only=True)
class BlurFilter:
    min_laplacian_var: float  # variance of the Laplacian of the grey image_size frame; below: rejected


@dataclass(kw_only=True)
class ExposureFilter:
    min_mean: float = 0.0  # mean grey level (0-255) of the image_size frame; darker: rejected
    max_mean: float = 255.0  # brighter: rejected


@dataclass(kw_only=True)
class NearDuplicateFilter:
    phash_hamming: int  # 64-bit perceptual hashes this many bits apart or closer are near duplicates
    # clip: replaced during the build; source / dataset: marked by a pass after it (column duplicate_of)
    scope: Literal["clip", "source", "dataset"] = "clip"


@dataclass(kw_only=True)
class CaptionFilter:
    min_words: int  # words of the clip's own text (the caption without the embodiment prefix)


@dataclass(kw_only=True)
class Filters:
    """Data quality filters, all off by default (the paper filters nothing). See docs/datasets.md, "Quality filters"."""

    blur: BlurFilter | None = None
    exposure: ExposureFilter | None = None
    near_duplicates: NearDuplicateFilter | None = None
    caption: CaptionFilter | None = None
    # frames of the window looked at per clip, first choice included, before a clip keeps what passed
    max_frames_tried: int = 32

    def frame_filters_on(self) -> bool:
        dedup_in_clip = self.near_duplicates is not None and self.near_duplicates.scope == "clip"
        return self.blur is not None or self.exposure is not None or dedup_in_clip

    def check(self, problems: list[str]) -> None:
        if self.blur is not None and isinstance(self.blur.min_laplacian_var, float) and self.blur.min_laplacian_var < 0:
            problems.append(f"filters.blur.min_laplacian_var: must be >= 0, got {self.blur.min_laplacian_var}")
        e = self.exposure
        numbers = e is not None and isinstance(e.min_mean, float) and isinstance(e.max_mean, float)
        if numbers and not 0 <= e.min_mean < e.max_mean <= 255:
            problems.append(f"filters.exposure: need 0 <= min_mean < max_mean <= 255, got min_mean {e.min_mean}, "
                            f"max_mean {e.max_mean}")
        if self.near_duplicates is not None:
            _check_range(self.near_duplicates.phash_hamming, "filters.near_duplicates.phash_hamming", 0, 32, problems)
        if self.caption is not None:
            _check_range(self.caption.min_words, "filters.caption.min_words", 1, 1000, problems)
        _check_range(self.max_frames_tried, "filters.max_frames_tried", 1, 10**6, problems)


@dataclass(kw_only=True)
class DataRecipe:
    name: str  # names the manifest
    sources: list[SourceConfig]
    seed: int = 0  # frame choice is a pure function of (seed, source, clip_id)
    frames_per_clip: int = 4  # paper: four random frames per clip ...
    window: Literal["middle_third", "whole"] = "middle_third"  # ... from the middle third
    short_clip: Literal["widen", "skip"] = "widen"  # window shorter than frames_per_clip (docs/datasets.md, Sampling rule)
    image_size: int = PAPER_IMAGE_SIZE  # stored JPEG side: short-side resize, then centre crop
    jpeg_quality: int = 95
    caption_template: str = "{embodiment} {text}"  # fields: embodiment, text, source, clip_id
    clips_per_shard: int = 256  # ~1000 rows / ~20 MB per shard at the defaults
    clip_timeout_s: float = 300.0  # a clip taking longer is killed and recorded as failed
    # an image or video frame whose header declares more pixels fails its clip (image_too_large),
    # before decoding
    max_image_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
    filters: Filters = field(default_factory=Filters)  # quality filters and near-duplicate removal (off)

    def to_dict(self) -> dict[str, Any]:
        def clean(obj: Any) -> Any:
            if dataclasses.is_dataclass(obj):
                return {f.name: clean(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
            if isinstance(obj, list):
                return [clean(v) for v in obj]
            return obj

        return clean(self)

    def sha256(self) -> str:
        data = self.to_dict()
        if data["max_image_pixels"] == DEFAULT_MAX_IMAGE_PIXELS:
            del data["max_image_pixels"]  # at its default: the hash of recipes written before the field
        for src in data["sources"]:
            for key in ("dataset", "release", "license"):  # likewise for the provenance fields
                if src.get(key) is None:
                    src.pop(key, None)
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()

    def frames_for(self, source: SourceConfig) -> int:
        return source.frames_per_clip or self.frames_per_clip

    def template_for(self, source: SourceConfig) -> str:
        return source.caption_template or self.caption_template


# $VAR, ${VAR}, or ${VAR:-default} (the default is used when VAR is unset or empty)
_ENV = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}|\$([A-Za-z_][A-Za-z0-9_]*)")


def _expand(value: str, key: str, problems: list[str]) -> str:
    def sub(m: re.Match) -> str:
        var, default = m.group(1) or m.group(3), m.group(2)
        if os.environ.get(var):
            return os.environ[var]
        if default is not None:
            return default
        problems.append(f"{key}: environment variable ${var} is not set")
        return m.group(0)

    return os.path.expanduser(_ENV.sub(sub, value))


def parse_recipe(data: Any, origin: str, base_dir: Path, check_paths: bool = True) -> DataRecipe:
    """Validate plain data into a DataRecipe; raises RecipeError listing every problem."""
    problems: list[str] = []
    if not isinstance(data, dict):
        raise RecipeError(origin, [f"top level must be a mapping, got {type(data).__name__}"])
    raw_sources = data.get("sources")
    if not isinstance(raw_sources, list) or not raw_sources:
        problems.append("sources: required, a non-empty list of sources")
        raw_sources = []
    sources: list[SourceConfig] = []
    for i, raw in enumerate(raw_sources):
        key = f"sources[{i}]"
        kind = raw.get("kind") if isinstance(raw, dict) else None
        if kind not in SOURCE_CONFIGS:
            problems.append(f"{key}.kind: must be one of {', '.join(SOURCE_CONFIGS)}, got {quote_value(kind)}")
            continue
        cfg = from_dict(SOURCE_CONFIGS[kind], raw, key, problems)
        if cfg is None:
            continue
        if not cfg.embodiment:
            cfg.embodiment = cfg.default_embodiment
        for name, _ in cfg.paths():
            value = getattr(cfg, name)
            if isinstance(value, list):
                value = [_resolve_path(v, f"{key}.{name}[{j}]", base_dir, problems) for j, v in enumerate(value)]
            elif isinstance(value, str):
                value = _resolve_path(value, f"{key}.{name}", base_dir, problems)
            setattr(cfg, name, value)
        if check_paths:
            for name, p in cfg.paths():
                try:
                    found = not isinstance(p, str) or fs.exists(p)
                except Exception as e:  # noqa: BLE001 - a remote store's own errors (credentials, endpoint)
                    problems.append(f"{key}.{name}: cannot read {p}: {type(e).__name__}: {e}")
                    continue
                if not found:
                    problems.append(f"{key}.{name}: path does not exist: {p}")
        if cfg.max_clips is not None and cfg.max_clips < 1:
            problems.append(f"{key}.max_clips: must be >= 1, got {cfg.max_clips}")
        if cfg.frames_per_clip is not None and cfg.frames_per_clip < 1:
            problems.append(f"{key}.frames_per_clip: must be >= 1, got {cfg.frames_per_clip}")
        if cfg.caption_template is not None:
            _check_template(cfg.caption_template, f"{key}.caption_template", problems)
        if cfg.license is not None:
            from ..licenses import license_problem, spdx_id

            if (why := license_problem(str(cfg.license))) is not None:
                problems.append(f"{key}.license: {why}")
            else:
                cfg.license = spdx_id(str(cfg.license))
        cfg.check(key, problems)
        sources.append(cfg)
    top = {k: v for k, v in data.items() if k != "sources"}
    top["sources"] = []
    recipe = from_dict(DataRecipe, top, "", problems)
    if recipe is not None:
        recipe.sources = sources
        _check_range(recipe.frames_per_clip, "frames_per_clip", 1, 1000, problems)
        _check_range(recipe.image_size, "image_size", 16, 4096, problems)
        _check_range(recipe.jpeg_quality, "jpeg_quality", 1, 100, problems)
        _check_range(recipe.clips_per_shard, "clips_per_shard", 1, 10**7, problems)
        _check_range(recipe.max_image_pixels, "max_image_pixels", 1, 10**11, problems)
        if isinstance(recipe.clip_timeout_s, float) and recipe.clip_timeout_s <= 0:
            problems.append(f"clip_timeout_s: must be > 0, got {recipe.clip_timeout_s}")
        if isinstance(recipe.caption_template, str):
            _check_template(recipe.caption_template, "caption_template", problems)
        if isinstance(recipe.filters, Filters):
            recipe.filters.check(problems)
        else:
            recipe.filters = Filters()  # `filters:` given empty, or already reported
        if isinstance(recipe.name, str) and not re.fullmatch(r"[A-Za-z0-9_.-]+", recipe.name):
            problems.append(f"name: use letters, digits, '_', '.', '-' only, got {quote_value(recipe.name)}")
    if problems:
        raise RecipeError(origin, problems)
    return recipe


def _resolve_path(value: str, key: str, base_dir: Path, problems: list[str]) -> str:
    if not isinstance(value, str):
        return value
    expanded = _expand(value, key, problems)
    if fs.is_remote(expanded):  # s3://, gs://, http(s)://: read where it is (scr_ft.fs)
        return expanded.rstrip("/")
    expanded = fs.local_path(expanded)
    return str((base_dir / expanded).resolve()) if not os.path.isabs(expanded) else expanded


def _check_range(value: Any, key: str, lo: int, hi: int, problems: list[str]) -> None:
    if isinstance(value, int) and not lo <= value <= hi:
        problems.append(f"{key}: must be in [{lo}, {hi}], got {value}")


def _check_template(template: str, key: str, problems: list[str]) -> None:
    try:
        template.format(embodiment="", text="", source="", clip_id="")
    except (KeyError, IndexError, ValueError) as e:
        problems.append(f"{key}: bad template {quote_value(template)} ({quote_value(str(e))}); fields: embodiment, text, source, clip_id")
        return
    if "{text}" not in template:
        problems.append(f"{key}: template {quote_value(template)} must contain {{text}}")


def load_recipe(path: str | os.PathLike, overrides: list[str] | None = None, check_paths: bool = True) -> DataRecipe:
    """Read a recipe YAML (safe, no aliases: `read_config_data`), apply `key=value` overrides, validate, resolve paths."""
    path = Path(path)
    data = read_config_data(path, error=RecipeError)
    data = with_overrides(data, overrides, str(path), error=RecipeError)
    # relative to the recipe as named, not to a symlink's target (data_recipes/demo.yaml links into the package)
    return parse_recipe(data, str(path), Path(os.path.abspath(path)).parent, check_paths=check_paths)
