"""scr-ft: fine-tune Stable Diffusion into a visual representation for robot control."""

__version__ = "0.1.0"

__all__ = ["SCREncoder", "__version__"]


def __getattr__(name: str):
    # heavy (torch, diffusers): imported on first use, so `import scr_ft` and `scr-ft --help` stay fast
    if name == "SCREncoder":
        from .encoder import SCREncoder

        return SCREncoder
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
