"""scr-ft: fine-tune Stable Diffusion into a visual representation for robot control."""

__version__ = "0.1.0"
