"""The Stable Control Representation: `SCREncoder.from_pretrained(folder, preset=...)`."""

from .attention import AttentionMaps
from .config import CONFIG_FILE, LAYER_ORDER, PAPER_LAYERS, PRESETS, EncoderConfig, preset_config
from .model import SCREncoder, block_channels, build_compression_layer

__all__ = [
           "CONFIG_FILE",
           "LAYER_ORDER",
           "PAPER_LAYERS",
           "PRESETS",
           "AttentionMaps",
           "EncoderConfig",
           "SCREncoder",
           "block_channels",
           "build_compression_layer",
           "preset_config",
]
