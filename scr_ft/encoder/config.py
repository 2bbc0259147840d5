"""The representation config (`scr_encoder.json`) and the paper's per-benchmark presets.

Layer names follow the U-Net's execution order: `down_0..3`, `mid`, `up_0..3`; each names the
output of that diffusers block (a down block's output is taken after its downsampler, so on
SD-1.5 at 256 px `down_1` is 8x8x640 and `down_2`, `down_3`, `mid` are 4x4x1280).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from ..config.parse import config_field as _f
from ..config.parse import from_dict, load_config_file
from ..config.typed import TypedConfig
from ..errors import ConfigError
from ..fs import write_json_atomic
from ..types import PAPER_IMAGE_SIZE

CONFIG_FILE = "scr_encoder.json"
CONFIG_VERSION = 1
LAYER_ORDER = ("down_0", "down_1", "down_2", "down_3", "mid", "up_0", "up_1", "up_2", "up_3")
PAPER_LAYERS = ("down_1", "down_2", "down_3", "mid")
LATENT_POLICIES = ("mean", "sample")
NOISE_POLICIES = ("fixed", "random")


@dataclass
class EncoderConfig(TypedConfig):
    config_name: ClassVar[str] = "encoder config"

    layers: tuple[str, ...] = _f(PAPER_LAYERS, "U-Net block outputs to concatenate, any of " + ", ".join(LAYER_ORDER))
    timestep: int = _f(0, "diffusion timestep: latents are noised to t and the U-Net is told t (0: no noise)")
    spatial_size: int = _f(8, "every selected map is bilinearly resized to this side before concatenation")
    prompt: str = _f("", "text prompt for the U-Net's cross-attention ('' is the unconditional prompt)")
    resolution: int = _f(PAPER_IMAGE_SIZE, "images are resized (shorter side) and centre-cropped to this side")
    latent: str = _f("mean", "VAE posterior: mean (deterministic) or sample (as the paper's training code)")
    noise: str = _f("fixed", "fixed: one seeded noise map shared by every image (features are a function "
                             "of the image alone); random: fresh noise on every call")
    seed: int = _f(0, "seed of the fixed noise map and of posterior samples")
    attention: bool = _f(False, "also return word-level cross-attention maps of the prompt (SCR-attn)")
    compression_dim: int = _f(2048, "flattened size after the compression layer (paper's table)")

    def __post_init__(self) -> None:
        self.layers = tuple(self.layers)

    def problems(self) -> list[str]:
        p = []
        bad = [x for x in self.layers if x not in LAYER_ORDER]
        if bad or not self.layers:
            p.append(f"layers: {list(bad) or 'empty'} not valid; choose from {', '.join(LAYER_ORDER)}")
        if len(set(self.layers)) != len(self.layers):
            p.append(f"layers: {list(self.layers)} repeats a layer")
        if not isinstance(self.timestep, int) or not 0 <= self.timestep < 1000:
            p.append(f"timestep: must be an integer in [0, 1000), got {self.timestep!r}")
        if self.spatial_size < 1:
            p.append(f"spatial_size: must be >= 1, got {self.spatial_size}")
        if self.resolution < 8 or self.resolution % 8:
            p.append(f"resolution: must be a positive multiple of 8 (the VAE downsamples x8), got {self.resolution}")
        if self.latent not in LATENT_POLICIES:
            p.append(f"latent: {self.latent!r} is not one of {', '.join(LATENT_POLICIES)}")
        if self.noise not in NOISE_POLICIES:
            p.append(f"noise: {self.noise!r} is not one of {', '.join(NOISE_POLICIES)}")
        if self.compression_dim < 1:
            p.append(f"compression_dim: must be >= 1, got {self.compression_dim}")
        return p

    def ordered_layers(self) -> tuple[str, ...]:
        """The selected layers in the order the U-Net computes them (the concatenation order)."""
        return tuple(x for x in LAYER_ORDER if x in self.layers)


# The paper's Table "Hyperparameters". Every benchmark uses mid + down[1-3]; prompt "Yes" rows
# take the task's own text at run time, so their preset prompt is a placeholder the caller replaces.
PRESETS: dict[str, dict[str, Any]] = {
    "metaworld": {"timestep": 200, "compression_dim": 3072},
    "franka_kitchen": {"timestep": 0, "compression_dim": 2048},
    "imagenav": {"timestep": 0, "compression_dim": 2048},
    "ovmm": {"timestep": 100, "attention": True, "compression_dim": 2048},
    "referring_expressions": {"timestep": 0, "compression_dim": 8192},
    "grasp_prediction": {"timestep": 0, "compression_dim": 8192},
}
# Which presets expect a task prompt (paper: "Prompt: Yes"); `prompt=` supplies it.
PROMPTED = ("ovmm", "referring_expressions")
DEFAULT_PRESET = "franka_kitchen"


def preset_config(name: str, **overrides: Any) -> EncoderConfig:
    """Raises: ValueError for an unknown preset name; ConfigError (a ValueError) for bad overrides."""
    if name not in PRESETS:
        raise ValueError(f"preset {name!r} unknown; choose from {', '.join(PRESETS)}")
    cfg = EncoderConfig.from_dict({**PRESETS[name], **overrides}, source=f"encoder preset {name}")
    cfg.validate()
    return cfg


def write_encoder_file(out_dir: str | Path, default_preset: str = DEFAULT_PRESET,
                       trained_with: dict[str, Any] | None = None) -> Path:
    """Write `scr_encoder.json`: the default config plus every preset, fully resolved.

    `trained_with` records what the model was made with, so no consumer has to be told again:
    `resolution` (the training side: every config in the file encodes at it), `base_model`, and
    `preset`, the preset chosen at export (None: each consumer's own, e.g. a probe suite's).
    The file then also records the default config's `timestep` and `prompt` there.
    """
    trained = dict(trained_with or {})
    side = {"resolution": trained["resolution"]} if trained.get("resolution") else {}
    config = preset_config(default_preset, **side)
    doc: dict[str, Any] = {
        "format_version": CONFIG_VERSION,
        "default_preset": default_preset,
        "config": config.to_dict(),
        "presets": {name: preset_config(name, **side).to_dict() for name in PRESETS},
        "prompted_presets": list(PROMPTED),
    }
    if trained_with is not None:
        doc["trained_with"] = {"resolution": config.resolution, "preset": trained.get("preset"),
                               "timestep": config.timestep, "prompt": config.prompt,
                               "base_model": trained.get("base_model")}
    path = Path(out_dir) / CONFIG_FILE
    write_json_atomic(path, doc)
    return path


def recorded_settings(doc: dict[str, Any] | None) -> dict[str, Any]:
    """What an scr_encoder.json says its model was trained with (`trained_with`, unset entries
    dropped); {} for a plain SD folder or an export written before the file recorded it."""
    trained = (doc or {}).get("trained_with") or {}
    return {k: v for k, v in trained.items() if v is not None} if isinstance(trained, dict) else {}


def resolve_config(doc: dict[str, Any] | None, preset: str | None = None, overrides: dict[str, Any] | None = None,
                   source: str = "encoder config") -> EncoderConfig:
    """The one place a representation config (timestep, resolution, prompt, ...) is decided.

    Lowest first: the paper's franka_kitchen preset < the file's default config < `preset` (the
    file's copy, which encodes at the trained resolution; else the table's) < `overrides`.

    Raises:
        ValueError: unknown preset; ConfigError (a ValueError) for bad fields, named with `source`.
    """
    if preset is not None:
        values = (doc or {}).get("presets", {}).get(preset) or preset_config(preset).to_dict()
    elif doc is not None:
        values = doc["config"]
    else:
        values = preset_config(DEFAULT_PRESET).to_dict()
    config = EncoderConfig.from_dict({**values, **(overrides or {})}, source=source)
    config.validate()
    return config


def read_encoder_file(folder: str | Path | None) -> dict[str, Any] | None:
    """The parsed `scr_encoder.json` of a folder, or None when it has none (or folder is None).

    Its default config and every preset are checked as EncoderConfig fields, all at once.

    Raises:
        ConfigError: (a ValueError) unreadable JSON, a format version this scr-ft does not read, or
            bad keys in `config` / `presets.NAME`, each named with the file.
    """
    if folder is None:
        return None
    path = Path(folder) / CONFIG_FILE
    if not path.is_file():
        return None
    doc = load_config_file(path)
    if doc.get("format_version") != CONFIG_VERSION:
        found = doc.get("format_version")
        raise ConfigError(str(path), [f"format_version: {found!r}, this scr-ft reads {CONFIG_VERSION}"])
    problems: list[str] = []
    from_dict(EncoderConfig, doc.get("config"), "config", problems, source=str(path))
    presets = doc.get("presets", {})
    if not isinstance(presets, dict):
        problems.append(f"presets: expected a mapping of preset name to config, got {type(presets).__name__}")
        presets = {}
    for name, values in presets.items():
        from_dict(EncoderConfig, values, f"presets.{name}", problems, source=str(path))
    if problems:
        raise ConfigError(str(path), problems)
    return doc
