"""Dataset sources, by recipe `kind`.

The kinds are listed once, in `config.recipe.SOURCE_CONFIGS` (kind -> its config type); each
Source class here names its kind, and the two must agree.
"""

from ..config.recipe import SOURCE_CONFIGS, SourceConfig
from .base import Source, SourceError
from .bridge import BridgeSource
from .epic_kitchens import EpicKitchensSource
from .lerobot import LeRobotSource
from .mcap import McapSource
from .probe_demos import ProbeDemosSource
from .ssv2 import SSv2Source

_CLASSES = (EpicKitchensSource, SSv2Source, BridgeSource, LeRobotSource, McapSource, ProbeDemosSource)


def _registry() -> dict[str, type[Source]]:
    """Kind -> Source class, in the order of the one list of kinds: config.recipe.SOURCE_CONFIGS."""
    by_kind = {s.kind: s for s in _CLASSES}
    if set(by_kind) != set(SOURCE_CONFIGS):  # internal invariant: a kind added on one side only
        raise ImportError(f"source kinds {sorted(by_kind)} differ from the recipe's {sorted(SOURCE_CONFIGS)}")
    return {kind: by_kind[kind] for kind in SOURCE_CONFIGS}


SOURCES: dict[str, type[Source]] = _registry()


def build_source(cfg: SourceConfig) -> Source:
    return SOURCES[cfg.kind](cfg)


__all__ = ["SOURCES", "Source", "SourceError", "build_source"]
