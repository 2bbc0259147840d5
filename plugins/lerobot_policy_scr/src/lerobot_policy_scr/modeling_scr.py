"""`SCRPolicy`: behaviour cloning on a frozen SCR export, as a LeRobot policy.

    cameras [B, 3, H, W] in [0, 1] (each `observation.images.*`, in the config's order)
      -> scr_ft.policy.SCRBackbone: the frozen SCREncoder, then the SCR compression head per camera
      -> concatenated with the normalised `observation.state` (when the dataset has one)
      -> MLP (hidden_dims, activation) -> chunk_size normalised actions, MSE on the unpadded ones

The backbone is the one `scr-ft probe` trains (SCRBackbone wraps the probe's head), so a policy
here and the probe's BC differ only in who drives the training loop. A saved policy holds the
heads and the MLP; the frozen SD parts are left out of its state dict (SCREncoder drops them) and
come from `config.encoder` on load. `config.encoder_fingerprint` ties the policy to the export it
was trained on: loading it over another export (same path, new weights) is an error naming both.
"""

from __future__ import annotations

import hashlib
import logging
from collections import deque
from pathlib import Path

import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn

from .configuration_scr import SCRConfig

log = logging.getLogger(__name__)


def export_fingerprint(encoder: str) -> str:
    """sha256 (16 hex) of an export's checksums.sha256, which lists every weight file's own digest;
    empty for a folder without one (a plain diffusers SD folder) or a hub id."""
    sums = Path(encoder) / "checksums.sha256"
    return hashlib.sha256(sums.read_bytes()).hexdigest()[:16] if sums.is_file() else ""


def load_backbone(config: SCRConfig, cameras: list[str]):
    """The SCRBackbone of `config`, with the export named in any error."""
    from scr_ft.policy import SCRBackbone

    found = export_fingerprint(config.encoder)
    if config.encoder_fingerprint and found and found != config.encoder_fingerprint:
        raise ValueError(f"policy.encoder={config.encoder}: this export's weights (fingerprint {found}) are not the "
                         f"ones the policy was trained on ({config.encoder_fingerprint}); point --policy.encoder at "
                         "that export")
    if not config.encoder_fingerprint:
        config.encoder_fingerprint = found  # saved with the policy's config.json
    if not Path(config.encoder).is_dir() and (config.encoder.startswith((".", "/", "~")) or config.encoder.count("/") != 1):
        raise ValueError(f"policy.encoder={config.encoder}: no such SCR export folder (give an `scr-ft export` "
                         "folder or a hub id)")
    try:
        return SCRBackbone(config.encoder, config.preset, cameras=cameras, head="compression",
                           compression_dim=config.compression_dim or None, head_norm=config.head_norm,
                           device=config.device, dtype=config.encoder_dtype)
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"policy.encoder={config.encoder}: cannot load it as an SCR export: {e}") from e


class FeatureCache:
    """Frozen maps of dataset frames by their `index`, on disk, so epochs after the first skip the U-Net.

    One folder per (export, encoder config, dataset, cameras) under `config.feature_cache`: maps.npy
    (float16 [frames, cameras, C, s, s], a memory map) and filled.npy (a flag per frame, set after
    its maps are written). Training only, and only for frames LeRobot serves unaugmented (the
    default, `--dataset.image_transforms.enable=false`): a cached frame is the frame the encoder saw.
    """

    def __init__(self, folder: Path, frames: int, shape: tuple[int, ...]):
        import numpy as np

        folder.mkdir(parents=True, exist_ok=True)
        maps, filled = folder / "maps.npy", folder / "filled.npy"
        mode = "r+" if maps.is_file() and filled.is_file() else "w+"
        self.maps = np.lib.format.open_memmap(maps, mode, np.float16, (frames, *shape))
        self.filled = np.lib.format.open_memmap(filled, mode, np.bool_, (frames,))
        if self.maps.shape != (frames, *shape):
            raise ValueError(f"{folder}: cached maps {self.maps.shape}, expected {(frames, *shape)}; remove the folder")
        self.hits = self.misses = 0

    def get(self, index: Tensor, compute) -> Tensor:
        """Maps of frames `index` ([B]); `compute(rows)` gives those of the rows not cached yet."""
        import numpy as np

        idx = index.cpu().numpy().astype(np.int64)
        todo = np.flatnonzero(~self.filled[idx])
        self.hits += len(idx) - len(todo)
        self.misses += len(todo)
        if len(todo):
            fresh = compute(torch.from_numpy(todo)).to(torch.float16).cpu().numpy()
            self.maps[idx[todo]] = fresh
            self.maps.flush()
            self.filled[idx[todo]] = True  # after the maps: a killed run never flags a frame it did not write
            self.filled.flush()
        return torch.from_numpy(np.ascontiguousarray(self.maps[idx])).float()


def cache_folder(config: SCRConfig, encoder_config: dict, dataset_meta, cameras: list[str]) -> Path:
    import json

    doc = {"encoder": str(Path(config.encoder).resolve()) if Path(config.encoder).exists() else config.encoder,
           "fingerprint": config.encoder_fingerprint, "config": encoder_config, "dataset": dataset_meta.repo_id,
           "root": str(dataset_meta.root), "frames": dataset_meta.total_frames, "cameras": cameras}
    key = hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]
    return Path(config.feature_cache) / key


class SCRPolicy(PreTrainedPolicy):
    """LeRobot policy `scr` (see the module docstring)."""

    config_class = SCRConfig
    name = "scr"

    def __init__(self, config: SCRConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.cameras = list(config.image_features)
        self.backbone = load_backbone(config, self.cameras)  # by name: its errors name the camera
        state = config.robot_state_feature
        self.state_dim = state.shape[0] if state is not None else 0
        self.action_dim = config.action_feature.shape[0]
        act = {"tanh": nn.Tanh, "relu": nn.ReLU}[config.activation]
        width = self.backbone.output_shape[0] + self.state_dim
        layers: list[nn.Module] = [nn.BatchNorm1d(width)] if config.head_norm == "batch" else []  # as the probe's BC
        for hidden in config.hidden_dims:
            layers += [nn.Linear(width, hidden), act()]
            width = hidden
        self.mlp = nn.Sequential(*layers, nn.Linear(width, config.chunk_size * self.action_dim))
        self.cache = None
        meta = kwargs.get("dataset_meta")  # make_policy passes it when a dataset trains the policy
        if config.feature_cache and meta is not None:
            enc = self.backbone.encoder
            shape = (len(self.cameras), *enc.output_shape)
            self.cache = FeatureCache(cache_folder(config, enc.config.to_dict(), meta, self.cameras),
                                      meta.total_frames, shape)
        self.reset()

    # -- LeRobot's policy interface ----------------------------------------------------------
    def get_optim_params(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]  # the heads and the MLP; the encoder is frozen

    def reset(self) -> None:
        self._queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        self.eval()
        return self._actions(batch)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        self.eval()
        if not self._queue:
            chunk = self._actions(batch)[:, : self.config.n_action_steps]
            self._queue.extend(chunk.transpose(0, 1))  # [steps, B, A]
        return self._queue.popleft()

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        pred = self._actions(batch)
        target = batch[ACTION]
        if target.ndim == 2:  # a dataset without action chunks: one action per frame
            target = target.unsqueeze(1)
        err = F.mse_loss(pred, target, reduction="none")
        keep = ~batch["action_is_pad"].unsqueeze(-1) if "action_is_pad" in batch else torch.ones_like(err[..., :1], dtype=torch.bool)
        err = err * keep
        per_sample = err.flatten(1).sum(1) / keep.flatten(1).sum(1).clamp_min(1) / self.action_dim
        loss = per_sample if reduction == "none" else per_sample.mean()
        return loss, {"mse": float(per_sample.mean().detach())}

    # -- the model ----------------------------------------------------------------------------
    def camera_images(self, batch: dict[str, Tensor]) -> Tensor:
        """[B, cameras, 3, H, W] from the batch's camera keys, in the config's order."""
        missing = [k for k in self.cameras if k not in batch]
        if missing:
            have = sorted(k for k in batch if k.startswith("observation.images."))
            raise KeyError(f"policy.type=scr: camera(s) {missing} missing from the batch, which has {have}; the policy "
                           f"was trained on {self.cameras}")
        return torch.stack([batch[k] for k in self.cameras], dim=1)

    def _actions(self, batch: dict[str, Tensor]) -> Tensor:
        """Normalised actions [B, chunk_size, action_dim]."""
        with torch.no_grad():
            if self.cache is not None and self.training and "index" in batch:
                images = self.camera_images(batch)
                maps = self.cache.get(batch["index"], lambda rows: self.backbone.features(images[rows.to(images.device)]))
                maps = maps.to(images.device)
            else:
                maps = self.backbone.features(self.camera_images(batch))
        z = self.backbone.head(maps)
        if self.state_dim:
            z = torch.cat([z, batch[OBS_STATE].to(z.dtype)], dim=1)
        return self.mlp(z).reshape(z.shape[0], self.config.chunk_size, self.action_dim)
