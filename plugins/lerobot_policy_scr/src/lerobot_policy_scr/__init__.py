"""LeRobot policy type `scr`: a frozen scr-ft export (SCR features), its compression head and a BC MLP.

Installing this distribution is all LeRobot needs: `lerobot-train` and `lerobot-eval` import every
installed `lerobot_policy_*` distribution, and importing this one registers `--policy.type=scr`
(configuration_scr.SCRConfig); LeRobot then finds modeling_scr.SCRPolicy and
processor_scr.make_scr_pre_post_processors by its naming convention.
"""

from .configuration_scr import SCRConfig

__all__ = ["SCRConfig"]
