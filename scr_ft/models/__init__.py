"""Model builders: the tiny SD-like test pipeline and the real SD-1.5 U-Net config."""

from .tiny import SD15_UNET_CONFIG, build_tiny_pipeline, sd15_unet_config

__all__ = ["SD15_UNET_CONFIG", "build_tiny_pipeline", "sd15_unet_config"]
