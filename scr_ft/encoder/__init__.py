"""The Stable Control Representation: `SCREncoder.from_pretrained(folder, preset=...)`."""

from .attention import AttentionMaps
from .config import CONFIG_FILE, LAYER_ORDER, PAPER_LAYERS, PRESETS, EncoderConfig, preset_config
from .head import HEAD_NORMS, build_compression_layer, compression_head, fit_compression_dim
from .model import SCREncoder, block_channels

__all__ = [
           "CONFIG_FILE",
           "HEAD_NORMS",
           "LAYER_ORDER",
           "PAPER_LAYERS",
           "PRESETS",
           "AttentionMaps",
           "EncoderConfig",
           "SCREncoder",
           "block_channels",
           "build_compression_layer",
           "compression_head",
           "fit_compression_dim",
           "preset_config",
]
