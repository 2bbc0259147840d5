"""robomimic: `SCRConv`, an SCR export as a robomimic visual backbone (a `ConvBase`).

robomimic's `VisualCore` builds its backbone by class name (`eval(backbone_class)` in
`robomimic.models.obs_core`, which star-imports `base_nets`), so importing this module also
registers `SCRConv` there; a config then names it:

    config.observation.encoder.rgb.core_kwargs.backbone_class = "SCRConv"
    config.observation.encoder.rgb.core_kwargs.backbone_kwargs = {"path": EXPORT, "preset": "franka_kitchen"}
    config.observation.encoder.rgb.core_kwargs.pool_class = None   # the compression head already gives a vector

robomimic hands the backbone float `[B, 3, H, W]` images in [0, 1] (its `process_obs`), which
SCRBackbone normalises and resizes itself. robomimic 0.3.0 (PyPI) installs on Python 3.11 with
`--no-deps`, but its import needs torchvision (a build matching the installed torch) and matplotlib
(docs/integrations.md says what was tried).
"""

from __future__ import annotations

from typing import Any

from .backbone import SCRBackbone

try:
    from robomimic.models import base_nets as _base_nets
    from robomimic.models import obs_core as _obs_core
except ImportError as e:  # robomimic itself, or torchvision / matplotlib it imports
    raise ImportError(f"scr_ft.policy.robomimic needs robomimic (pip install robomimic; it imports torchvision "
                      f"and matplotlib): {e}") from e


class SCRConv(_base_nets.ConvBase):
    """robomimic backbone: `self.nets` is an SCRBackbone with one camera (robomimic gives each camera its own
    VisualCore). head="compression": a flat [dim] vector (use pool_class=None); head="none": the frozen maps
    [C, s, s] (for robomimic's SpatialSoftmax pool). Other arguments are SCRBackbone's."""

    def __init__(self, input_channel: int = 3, path: str | None = None, preset: str | None = None,
                 head: str = "compression", compression_dim: int | None = None, head_norm: str = "group",
                 device: str | None = None, dtype: str | None = None, prompt: str | None = None,
                 overrides: dict[str, Any] | None = None):
        super().__init__()
        if input_channel != 3:
            raise ValueError(f"SCRConv: images must be RGB (3 channels), robomimic gives input_channel={input_channel}")
        if path is None:
            raise ValueError("SCRConv: backbone_kwargs needs path: the SCR export's folder (or hub id)")
        # robomimic keeps only the kwargs named in the signature, so EncoderConfig fields come as one dict
        self.nets = SCRBackbone(path, preset, cameras=1, head=head, compression_dim=compression_dim,
                                head_norm=head_norm, device=device, dtype=dtype, prompt=prompt, **(overrides or {}))

    def output_shape(self, input_shape: Any = None) -> list[int]:
        """The same for every input resolution: images are resized to the encoder's."""
        return list(self.nets.output_shape)


# robomimic resolves backbone_class by name in obs_core's namespace: make the name resolvable there
_obs_core.SCRConv = SCRConv
_base_nets.SCRConv = SCRConv
