"""Dataset sources, by recipe `kind`.

A kind is declared once: its config type names it (`class XConfig(SourceConfig, kind="x")`,
config/recipe.py: what a recipe may say), and its `Source` class here names that config and the
kind's published terms in its class line (`class XSource(Source, config=XConfig, dataset=..., license=...)`).
Importing this package imports every source module, which registers each class.
"""

from ..config.recipe import SOURCE_CONFIGS, SourceConfig
from . import bridge, epic_kitchens, lerobot, mcap, probe_demos, ssv2  # noqa: F401 - each registers its Source
from .base import REGISTERED, Source, SourceError

# every declared kind has its reader (a config without a Source class fails here, at import)
SOURCES: dict[str, type[Source]] = {kind: REGISTERED[kind] for kind in SOURCE_CONFIGS}


def build_source(cfg: SourceConfig) -> Source:
    return SOURCES[cfg.kind](cfg)


__all__ = ["SOURCES", "Source", "SourceError", "build_source"]
