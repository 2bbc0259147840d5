"""Which frames of a clip become samples: a window, then a seeded choice inside it."""

from .window import clip_rng, replacement_order, sample_positions, window_bounds

__all__ = ["clip_rng", "replacement_order", "sample_positions", "window_bounds"]
