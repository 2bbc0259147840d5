"""Behaviour cloning on frozen features, and closed-loop evaluation with the encoder in the loop.

Policy: [compression layer(features of the last `history` frames), normalised proprio] -> an MLP
(Franka-Kitchen, the paper's / AgentHive's: 2 x 256 tanh; Meta-World, the SCR authors': 3 x 256
ReLU) predicting normalised actions (demo mean/std); trained with MSE, Adam. The compression
layer (SCREncoder's conv + GroupNorm + ReLU) is trained with the MLP and applied to each frame
of the history window (shared weights), whose outputs are concatenated, oldest first. The
encoder stays frozen and its per-frame features come from the cache; a window is a gather of
frame indices (`history_index`), never a copy of the features.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from ..encoder import build_compression_layer
from .features import FeatureEncoder, TaskFeatures


def _compression_for(shape: tuple[int, ...], out_dim: int) -> tuple[nn.Module, int]:
    if len(shape) == 1:  # state vector: no compression
        return nn.Identity(), shape[0]
    c, s = shape[0], shape[-1]
    cells = s * s
    out_dim = max(cells, (out_dim // cells) * cells)  # the layer keeps the grid: a multiple of s^2
    return build_compression_layer(c, out_dim, s), out_dim


def history_index(lengths: list[int], history: int) -> torch.Tensor:
    """[N, history] frame indices of each frame's window (oldest first), within its own episode:
    frames before the episode's start repeat its first frame."""
    rows, start = [], 0
    offsets = torch.arange(history - 1, -1, -1)
    for n in lengths:
        t = torch.arange(start, start + n)
        rows.append(torch.maximum(t[:, None] - offsets[None, :], torch.tensor(start)))
        start += n
    return torch.cat(rows) if rows else torch.zeros((0, history), dtype=torch.long)


class BCPolicy(nn.Module):
    def __init__(self, feature_shape: tuple[int, ...], compression_dim: int, proprio_dim: int = 24,
                 hidden: int = 256, action_dim: int = 9, hidden_layers: int = 2, activation: str = "tanh",
                 history: int = 1):
        super().__init__()
        self.feature_shape, self.history = tuple(feature_shape), history
        self.compress, dim = _compression_for(self.feature_shape, compression_dim)
        act = {"tanh": nn.Tanh, "relu": nn.ReLU}[activation]
        layers, width = [], dim * history + proprio_dim
        for _ in range(hidden_layers):
            layers += [nn.Linear(width, hidden), act()]
            width = hidden
        self.mlp = nn.Sequential(*layers, nn.Linear(width, action_dim))
        for name in ("p_mean", "p_std", "a_mean", "a_std", "f_mean", "f_std"):
            self.register_buffer(name, torch.zeros(0))

    def set_normalisation(self, data: TaskFeatures) -> None:
        p, a = torch.from_numpy(data.proprio), torch.from_numpy(data.action)
        self.p_mean, self.p_std = p.mean(0), p.std(0).clamp_min(1e-3)
        self.a_mean, self.a_std = a.mean(0), a.std(0).clamp_min(1e-3)
        if data.features.ndim == 2:  # a state vector is normalised too; image maps go through GroupNorm
            self.f_mean, self.f_std = data.features.mean(0), data.features.std(0).clamp_min(1e-3)

    def forward(self, features: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """Normalised action prediction; features [B, history, *shape] (or [B, *shape] for history 1)."""
        if features.ndim == len(self.feature_shape) + 1:
            features = features.unsqueeze(1)
        if self.f_mean.numel():
            features = (features - self.f_mean) / self.f_std
        b = features.shape[0]
        z = self.compress(features.flatten(0, 1)).reshape(b, -1)  # one compression per frame, concatenated
        return self.mlp(torch.cat([z, (proprio - self.p_mean) / self.p_std], dim=1))

    @torch.no_grad()
    def act(self, features: torch.Tensor, proprio: np.ndarray) -> np.ndarray:
        p = torch.as_tensor(proprio, dtype=torch.float32, device=self.p_mean.device)
        a = self(features.to(p.device), p) * self.a_std + self.a_mean
        return a.clamp(-1, 1).cpu().numpy()


@dataclass
class TrainResult:
    best_success: float
    best_epoch: int
    history: list[dict] = field(default_factory=list)  # {"epoch", "loss", "success"} per evaluation
    best_frames: list[list[np.ndarray]] = field(default_factory=list)  # video episodes of the best evaluation
    seconds_train: float = 0.0
    seconds_eval: float = 0.0


def train_bc(data: TaskFeatures, epochs: int, batch_size: int, lr: float, hidden: int, compression_dim: int,
             seed: int, evaluate=None, eval_every: int = 0, device: str = "cpu", hidden_layers: int = 2,
             activation: str = "tanh", history: int = 1) -> TrainResult:
    """Train one policy; `evaluate(policy) -> (success_rate, frames)` runs every `eval_every` epochs and
    after the last one. The best evaluation is kept (the paper's protocol)."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    policy = BCPolicy(tuple(data.features.shape[1:]), compression_dim, data.proprio.shape[1], hidden,
                      data.action.shape[1], hidden_layers, activation, history).to(device)
    policy.set_normalisation(data)
    policy.to(device)
    feats = data.features.to(device)
    window = history_index(data.lengths, history).to(device)
    prop = torch.from_numpy(data.proprio).to(device)
    target = ((torch.from_numpy(data.action).to(device) - policy.a_mean) / policy.a_std)
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    n = len(feats)
    res = TrainResult(best_success=-1.0, best_epoch=-1)
    t_train = t_eval = 0.0
    loss_sum = 0.0
    for epoch in range(1, epochs + 1):
        t0 = time.perf_counter()
        policy.train()
        order = torch.randperm(n, generator=gen).to(device)
        loss_sum, batches = 0.0, 0
        for i in range(0, n, batch_size):
            idx = order[i:i + batch_size]
            loss = nn.functional.mse_loss(policy(feats[window[idx]], prop[idx]), target[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            loss_sum, batches = loss_sum + loss.item(), batches + 1
        t_train += time.perf_counter() - t0
        if evaluate is not None and ((eval_every and epoch % eval_every == 0) or epoch == epochs):
            t0 = time.perf_counter()
            policy.eval()
            success, frames = evaluate(policy)
            t_eval += time.perf_counter() - t0
            res.history.append({"epoch": epoch, "loss": loss_sum / max(1, batches), "success": success})
            if success > res.best_success:
                res.best_success, res.best_epoch, res.best_frames = success, epoch, frames
    res.seconds_train, res.seconds_eval = t_train, t_eval
    if evaluate is None:
        res.history.append({"epoch": epochs, "loss": loss_sum, "success": None})
    res.policy = policy
    return res


def rollout(policy: BCPolicy, encoder: FeatureEncoder, envs: list, camera: str | None, seeds: list[int],
            video_episodes: int = 0, encode_batch: int = 32, action_fn=None,
            stop_at_success: bool = True) -> tuple[float, list[list[np.ndarray]]]:
    """Success rate over `seeds`, running `len(envs)` episodes in lockstep so the encoder sees batches.

    `action_fn(proprio [B, P]) -> actions` replaces the policy (e.g. a random-action baseline).
    `stop_at_success`: an episode ends at its first success (Franka-Kitchen); otherwise it runs to
    the horizon and the env's success at the last step counts (Meta-World, the authors' protocol).
    Returns the success rate and the frames of the first `video_episodes` episodes.
    """
    history = policy.history if policy is not None else 1
    from .demos import jpeg_roundtrip

    successes, videos = [], []
    for start in range(0, len(seeds), len(envs)):
        wave = seeds[start:start + len(envs)]
        active = envs[:len(wave)]
        obs = [env.reset(s).proprio for env, s in zip(active, wave, strict=True)]
        alive = list(range(len(wave)))
        windows: dict[int, list[torch.Tensor]] = {}  # per episode: features of its last `history` frames
        frames: dict[int, list[np.ndarray]] = {i: [] for i in range(len(wave)) if start + i < video_episodes}
        while alive:
            imgs = None
            if camera is not None and (encoder.is_image or frames):
                imgs = {i: jpeg_roundtrip(active[i].render(camera)) for i in alive}  # the demos' JPEG path
                for i, seq in frames.items():
                    if i in imgs:
                        seq.append(imgs[i])
            proprio = np.stack([obs[i] for i in alive])
            if action_fn is not None:
                actions = action_fn(proprio)
            else:
                if encoder.is_image:
                    feats = encoder.encode(np.stack([imgs[i] for i in alive]), batch=encode_batch)
                else:
                    feats = torch.from_numpy(np.stack([active[i].task_state() for i in alive]))
                for k, i in enumerate(alive):
                    w = windows.setdefault(i, [feats[k]] * history)  # the first frame fills the window
                    w.append(feats[k])
                    del w[0]
                actions = policy.act(torch.stack([torch.stack(windows[i]) for i in alive]), proprio)
            still = []
            for k, i in enumerate(alive):
                r = active[i].step(actions[k])
                obs[i] = r.proprio
                if not ((r.success and stop_at_success) or r.done):
                    still.append(i)
            alive = still
        successes += [env.success for env in active]
        videos += [frames[i] for i in sorted(frames)]
    return float(np.mean(successes)) if successes else 0.0, videos
