"""The Franka-Kitchen encoder probe: scripted demos, BC on frozen features, success rates.

Needs the `probe` extra (gymnasium, gymnasium-robotics, mujoco<3.12); every simulator import
happens inside functions, so importing this package is cheap and works without it.
"""

from .config import ProbeConfig
from .features import KINDS, EncoderSpec, FeatureEncoder
from .hooks import ensure_proxy_demos, offline_action_error, probe_for_export
from .report import ProbeResult, results_markdown
from .run import run_probe

__all__ = [
    "KINDS",
    "EncoderSpec",
    "FeatureEncoder",
    "ProbeConfig",
    "ProbeResult",
    "ensure_proxy_demos",
    "offline_action_error",
    "probe_for_export",
    "results_markdown",
    "run_probe",
]
