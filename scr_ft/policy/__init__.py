"""SCR features where robot learners train policies: `SCRBackbone`, one `torch.nn.Module` (a frozen
export + the paper's compression head), and its adapters (docs/integrations.md):

- diffusion_policy: `make_backbone`, a Hydra `_target_` for MultiImageObsEncoder's `rgb_model`;
- robomimic: `scr_ft.policy.robomimic.SCRConv`, a `ConvBase` (needs robomimic installed);
- LeRobot: the `lerobot_policy_scr` plugin (plugins/lerobot_policy_scr).

Importing this package needs torch only (diffusers and transformers load with an export).
"""

from .backbone import HEADS, SCRBackbone, make_backbone

__all__ = ["HEADS", "SCRBackbone", "make_backbone"]
