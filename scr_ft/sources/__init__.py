"""Dataset sources, by recipe `kind`."""

from ..config.recipe import SourceConfig
from .base import Source, SourceError
from .bridge import BridgeSource
from .epic_kitchens import EpicKitchensSource
from .lerobot import LeRobotSource
from .mcap import McapSource
from .probe_demos import ProbeDemosSource
from .ssv2 import SSv2Source

SOURCES: dict[str, type[Source]] = {
    s.kind: s for s in (EpicKitchensSource, SSv2Source, BridgeSource, LeRobotSource, McapSource, ProbeDemosSource)
}


def build_source(cfg: SourceConfig) -> Source:
    return SOURCES[cfg.kind](cfg)


__all__ = ["SOURCES", "Source", "SourceError", "build_source"]
