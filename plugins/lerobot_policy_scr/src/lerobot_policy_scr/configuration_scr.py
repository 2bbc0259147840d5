"""`SCRConfig`: LeRobot's policy type `scr` (`--policy.type=scr --policy.encoder=EXPORT`).

The policy is the scr-ft probe's behaviour cloning on a frozen SCR export, as a LeRobot policy:
every camera (`observation.images.*`) -> the frozen SCREncoder -> the SCR compression head (one
per camera, trained) -> concatenated with `observation.state` when the dataset has it -> an MLP ->
`chunk_size` actions. Images enter in [0, 1] (LeRobot's frames) and the encoder normalises them
itself, so VISUAL is not normalised here; state and action use LeRobot's mean/std normaliser.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.optim.optimizers import AdamConfig

HEAD_NORMS = ("group", "batch")
ACTIVATIONS = ("tanh", "relu")


@PreTrainedConfig.register_subclass("scr")
@dataclass
class SCRConfig(PreTrainedConfig):
    """Fields (each a `--policy.NAME=...` flag of lerobot-train):

    encoder: an scr-ft export folder or hub id (`scr-ft export OUT`; any diffusers SD folder works too).
        Saved with the policy: a reloaded policy reads the same export.
    preset: SCREncoder preset (None: the export's own, from its scr_encoder.json).
    compression_dim: output size of each camera's compression head (0: the preset's, 2048 for
        franka_kitchen; rounded to a multiple of the feature grid's cells).
    head_norm: `group` (GroupNorm in the head, scr-ft probe's default) or `batch` (the SCR authors').
    hidden_dims / activation: the MLP after the heads (the probe's Franka-Kitchen MLP: 2 x 256 tanh).
    chunk_size / n_action_steps: actions predicted per call, and how many of them run before the
        policy is asked again (1 / 1: one action per step, as the probe's BC).
    encoder_fingerprint: filled in when the policy is made: the export's checksums.sha256 digest
        (empty for exports without one), checked again whenever the policy is loaded.
    feature_cache: a folder for frozen features of dataset frames (empty: off; see modeling_scr).
    """

    n_obs_steps: int = 1
    chunk_size: int = 1
    n_action_steps: int = 1

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,  # the encoder normalises [0, 1] frames itself
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )

    encoder: str = ""
    preset: str | None = None
    compression_dim: int = 0
    head_norm: str = "group"
    hidden_dims: list[int] = field(default_factory=lambda: [256, 256])
    activation: str = "tanh"
    encoder_dtype: str | None = None  # fp32 / fp16 / bf16; None: SCREncoder's default for the device
    encoder_fingerprint: str = ""
    feature_cache: str = ""

    # the probe's BC optimiser (Adam, no weight decay)
    optimizer_lr: float = 1e-4
    optimizer_weight_decay: float = 0.0
    optimizer_grad_clip_norm: float = 10.0

    def __post_init__(self) -> None:
        super().__post_init__()
        problems = []
        if self.head_norm not in HEAD_NORMS:
            problems.append(f"head_norm {self.head_norm!r} unknown; choose from {', '.join(HEAD_NORMS)}")
        if self.activation not in ACTIVATIONS:
            problems.append(f"activation {self.activation!r} unknown; choose from {', '.join(ACTIVATIONS)}")
        if self.n_obs_steps != 1:
            problems.append(f"n_obs_steps {self.n_obs_steps}: only 1 is supported")
        if not 1 <= self.n_action_steps <= self.chunk_size:
            problems.append(f"n_action_steps {self.n_action_steps} must be in 1..chunk_size ({self.chunk_size})")
        if self.compression_dim < 0 or any(h <= 0 for h in self.hidden_dims):
            problems.append("compression_dim must be >= 0 and every hidden_dims entry > 0")
        if problems:
            raise ValueError("policy.type=scr: " + "; ".join(problems))

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay,
                          grad_clip_norm=self.optimizer_grad_clip_norm)

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        if not self.encoder:
            raise ValueError("policy.type=scr needs an SCR export: --policy.encoder=PATH_OR_HUB_ID "
                             "(an `scr-ft export` folder)")
        if not self.image_features:
            raise ValueError("policy.type=scr needs at least one camera (an observation.images.* feature); "
                             f"the inputs are {sorted(self.input_features)}")
        for key, ft in self.image_features.items():
            if len(ft.shape) != 3 or ft.shape[0] != 3:
                raise ValueError(f"camera {key}: shape {tuple(ft.shape)}, the SCR encoder takes RGB (3, H, W)")
        if self.action_feature is None:
            raise ValueError("policy.type=scr needs an `action` output feature")

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
