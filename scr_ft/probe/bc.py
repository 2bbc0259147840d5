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
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from ..encoder.head import HEAD_NORMS, compression_head
from .features import FeatureEncoder, TaskFeatures

LR_SCHEDULES = ("constant", "cosine")


def _compression_for(shape: tuple[int, ...], out_dim: int, head_norm: str = "group") -> tuple[nn.Module, int]:
    if len(shape) == 1:  # state vector: no compression
        return nn.Identity(), shape[0]
    return compression_head(shape, out_dim, head_norm)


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
                 history: int = 1, head_norm: str = "group"):
        super().__init__()
        if head_norm not in HEAD_NORMS:
            raise ValueError(f"head_norm {head_norm!r} unknown; choose from {', '.join(HEAD_NORMS)}")
        self.feature_shape, self.history, self.head_norm = tuple(feature_shape), history, head_norm
        self.compress, dim = _compression_for(self.feature_shape, compression_dim, head_norm)
        act = {"tanh": nn.Tanh, "relu": nn.ReLU}[activation]
        layers, width = [], dim * history + proprio_dim
        if head_norm == "batch":
            layers.append(nn.BatchNorm1d(width))  # the SCR authors' MLP input normalisation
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
        if data.features.ndim == 2 and data.features.shape[1]:  # vectors are normalised too; maps go through GroupNorm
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
             activation: str = "tanh", history: int = 1, lr_schedule: str = "constant", head_norm: str = "group",
             threads: int = 0) -> TrainResult:
    """Train one policy; `evaluate(policy) -> (success_rate, frames)` runs every `eval_every` epochs and
    after the last one. The best evaluation is kept (the paper's protocol)."""
    many = None if evaluate is None else (lambda policies: [evaluate(policies[0])])
    return train_bc_many([(data, seed)], epochs, batch_size, lr, hidden, compression_dim, many, eval_every, device,
                         hidden_layers, activation, history, lr_schedule, head_norm, threads)[0]


class _Stacked:
    """The policies of several jobs (same shapes) trained as one model: every parameter and buffer is
    stacked along a new first dimension (one row per job), so one Adam step, one MLP `bmm` and one
    backward serve all jobs. Each job's rows see only its own loss (the losses are summed, the
    parameters are disjoint) and Adam is elementwise, so each job trains exactly as it would alone.

    The compression conv runs once per job on that job's batch: on a CPU a grouped convolution over
    the stacked channels measured slower than the separate ones (166 vs 3 x 42 ms forward + backward,
    [128, 256, 8, 8] inputs, one thread). Its inputs are channels-last (NHWC), where oneDNN's conv
    is ~1.4x faster than on NCHW for these 8 x 8 maps.
    """

    def __init__(self, policies: list[BCPolicy]):
        self.policies = policies
        first = policies[0]
        self.conv = not isinstance(first.compress, nn.Identity)
        self.params = {k: nn.Parameter(torch.stack([dict(p.named_parameters())[k].detach() for p in policies]))
                       for k, _ in first.named_parameters()}
        self.buffers = {k: torch.stack([dict(p.named_buffers())[k] for p in policies]) for k, _ in first.named_buffers()}
        self.linears = [i for i, m in enumerate(first.mlp) if isinstance(m, nn.Linear)]
        self.act = {nn.Tanh: torch.tanh, nn.ReLU: torch.relu}[type(first.mlp[self.linears[0] + 1])]
        self.bn_in = isinstance(first.mlp[0], nn.BatchNorm1d)
        self.training = True

    def parameters(self) -> list[nn.Parameter]:
        return list(self.params.values())

    def forward(self, feats: list[torch.Tensor], prop: torch.Tensor) -> torch.Tensor:
        """feats: per job [B, history, *shape] (maps as channels-last views); prop [J, B, P] -> [J, B, A]."""
        P, buf, first = self.params, self.buffers, self.policies[0]
        zs = []
        for j, f in enumerate(feats):
            bsz = f.shape[0]
            if not self.conv:
                if buf["f_mean"].numel():
                    f = (f - buf["f_mean"][j]) / buf["f_std"][j]
                zs.append(f.reshape(bsz, -1))
                continue
            y = nn.functional.conv2d(f.flatten(0, 1), P["compress.0.weight"][j], padding=1)
            norm = first.compress[1]
            if isinstance(norm, nn.GroupNorm):
                y = nn.functional.group_norm(y, 1, P["compress.1.weight"][j], P["compress.1.bias"][j], norm.eps)
            else:
                y = nn.functional.batch_norm(y, buf["compress.1.running_mean"][j], buf["compress.1.running_var"][j],
                                             P["compress.1.weight"][j], P["compress.1.bias"][j], self.training,
                                             norm.momentum, norm.eps)
            zs.append(torch.relu(y).reshape(bsz, -1))
        if self.conv and first.head_norm == "batch" and self.training:
            buf["compress.1.num_batches_tracked"] += 1
        h = torch.cat([torch.stack(zs), (prop - buf["p_mean"][:, None]) / buf["p_std"][:, None]], dim=2)
        if self.bn_in:
            h = torch.stack([self._bn_row(h[j], j) for j in range(len(feats))])
            if self.training:
                buf["mlp.0.num_batches_tracked"] += 1
        for k, i in enumerate(self.linears):
            h = torch.baddbmm(P[f"mlp.{i}.bias"][:, None], h, P[f"mlp.{i}.weight"].transpose(1, 2))
            if k < len(self.linears) - 1:
                h = self.act(h)
        return h

    def _bn_row(self, x: torch.Tensor, j: int) -> torch.Tensor:
        b, m = self.buffers, self.policies[0].mlp[0]
        return nn.functional.batch_norm(x, b["mlp.0.running_mean"][j], b["mlp.0.running_var"][j],
                                        self.params["mlp.0.weight"][j], self.params["mlp.0.bias"][j], self.training,
                                        m.momentum, m.eps)

    @torch.no_grad()
    def write_back(self) -> None:
        """Each job's rows into its own BCPolicy (what evaluation and the caller use)."""
        for j, policy in enumerate(self.policies):
            for k, t in policy.named_parameters():
                t.copy_(self.params[k][j])
            for k, t in policy.named_buffers():
                t.copy_(self.buffers[k][j])


def train_bc_many(jobs: list[tuple[TaskFeatures, int]], epochs: int, batch_size: int, lr: float, hidden: int,
                  compression_dim: int, evaluate=None, eval_every: int = 0, device: str = "cpu",
                  hidden_layers: int = 2, activation: str = "tanh", history: int = 1,
                  lr_schedule: str = "constant", head_norm: str = "group", threads: int = 0) -> list[TrainResult]:
    """Train one policy per (features, seed) job, all jobs as one stacked model (`_Stacked`), so that every
    evaluation sees them all at once: `evaluate(policies) -> [(success_rate, frames), ...]` (one closed-loop
    run whose encoder forwards batch across the jobs' cameras and seeds). Each job's policy is the one
    `train_bc` alone gives it (the same initialisation from its seed, the same batch order from its
    seed's generator; equal to float tolerance). `lr_schedule`: `constant` (the paper's) or `cosine`
    (per epoch down to 0 at the last: the final policy is not one noisy Adam step among many).
    `head_norm`: `group` (GroupNorm in the compression layer) or `batch` (the SCR authors' BatchNorm2d
    there and a BatchNorm1d on the MLP input; a final one-sample batch of an epoch is skipped, as
    BatchNorm cannot train on it). `threads` > 1: the jobs are split into that many stacks, trained side
    by side in Python threads on one torch thread each (torch's own intra-op threads measured 2.4x
    slower than one thread on a loaded 2-core machine: they spin at every op's barrier; separate
    stacks need no barrier). The evaluation keeps the caller's torch threads."""
    if lr_schedule not in LR_SCHEDULES:
        raise ValueError(f"lr_schedule {lr_schedule!r} unknown; choose from {', '.join(LR_SCHEDULES)}")
    if head_norm not in HEAD_NORMS:
        raise ValueError(f"head_norm {head_norm!r} unknown; choose from {', '.join(HEAD_NORMS)}")
    policies, gens, on_device, inputs = [], [], {}, []
    for data, seed in jobs:
        torch.manual_seed(seed)
        gens.append(torch.Generator().manual_seed(seed))
        policy = BCPolicy(tuple(data.features.shape[1:]), compression_dim, data.proprio.shape[1], hidden,
                          data.action.shape[1], hidden_layers, activation, history, head_norm).to(device)
        policy.set_normalisation(data)
        policy.to(device)
        policies.append(policy)
        if id(data) not in on_device:  # seeds of one camera share one device copy of its features
            f = data.features.to(device)
            if f.ndim == 4:  # maps: stored NHWC, so a gathered batch is a channels-last view
                f = f.permute(0, 2, 3, 1).contiguous()
            on_device[id(data)] = (f, history_index(data.lengths, history).to(device),
                                   torch.from_numpy(data.proprio).to(device), torch.from_numpy(data.action).to(device))
        inputs.append(on_device[id(data)])
    results = [TrainResult(best_success=-1.0, best_epoch=-1) for _ in jobs]
    losses = [0.0] * len(jobs)
    # one stacked model per group of jobs that batch together: same shapes and the same number of frames
    groups: dict[tuple, list[int]] = {}
    for j, (data, _) in enumerate(jobs):
        groups.setdefault((tuple(data.features.shape), data.proprio.shape[1], data.action.shape[1]), []).append(j)
    stacks = [g for members in groups.values() for g in _split(members, max(1, threads))]
    trainers = []
    for members in stacks:
        st = _Stacked([policies[j] for j in members])
        opt = torch.optim.Adam(st.parameters(), lr=lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs) if lr_schedule == "cosine" else None
        target = torch.stack([(inputs[j][3] - policies[j].a_mean) / policies[j].a_std for j in members])
        trainers.append((members, st, opt, sched, target))
    pool = ThreadPoolExecutor(len(trainers)) if len(trainers) > 1 else None
    caller_threads = torch.get_num_threads()

    def run_epoch(trainer):
        members, st, opt, sched, target = trainer
        _epoch(members, st, opt, target, inputs, gens, batch_size, device, losses, head_norm == "batch")
        if sched is not None:
            sched.step()

    for epoch in range(1, epochs + 1):
        t0 = time.perf_counter()
        if pool is None:
            run_epoch(trainers[0])
        else:
            torch.set_num_threads(1)  # one per stack: the stacks are the parallelism
            try:
                list(pool.map(run_epoch, trainers))
            finally:
                torch.set_num_threads(caller_threads)
        dt = (time.perf_counter() - t0) / len(jobs)  # one stacked run: each job carries its share
        for res in results:
            res.seconds_train += dt
        if evaluate is not None and ((eval_every and epoch % eval_every == 0) or epoch == epochs):
            for _, st, *_ in trainers:
                st.write_back()
            t0 = time.perf_counter()
            for p in policies:
                p.eval()
            outcomes = evaluate(policies)
            dt = (time.perf_counter() - t0) / len(jobs)
            for j, (res, (success, frames)) in enumerate(zip(results, outcomes, strict=True)):
                res.seconds_eval += dt
                res.history.append({"epoch": epoch, "loss": losses[j], "success": success})
                if success > res.best_success:
                    res.best_success, res.best_epoch, res.best_frames = success, epoch, frames
    if pool is not None:
        pool.shutdown()
    for _, st, *_ in trainers:
        st.write_back()
    for j, res in enumerate(results):
        if evaluate is None:
            res.history.append({"epoch": epochs, "loss": losses[j], "success": None})
        res.policy = policies[j]
    return results


def _split(members: list[int], parts: int) -> list[list[int]]:
    """`members` in at most `parts` contiguous chunks whose sizes differ by at most one."""
    parts = min(parts, len(members))
    k, r = divmod(len(members), parts)
    out, start = [], 0
    for i in range(parts):
        out.append(members[start:start + k + (i < r)])
        start += k + (i < r)
    return out


def _epoch(members, st: _Stacked, opt, target, inputs, gens, batch_size: int, device: str, losses: list[float],
           skip_single: bool) -> None:
    """One pass over each job's frames in its seed's order; per-job mean losses into `losses`."""
    st.training = True
    n = len(inputs[members[0]][0])
    orders = [torch.randperm(n, generator=gens[j]).to(device) for j in members]
    sums, batches = torch.zeros(len(members)), 0
    for i in range(0, n, batch_size):
        if skip_single and n - i == 1:
            break
        idx = [o[i:i + batch_size] for o in orders]
        feats, prop = [], []
        for k, j in enumerate(members):
            f, window, p, _ = inputs[j]
            g = f[window[idx[k]]]
            if g.ndim == 5:  # [B, history, H, W, C] -> [B, history, C, H, W], channels-last strides
                g = g.permute(0, 1, 4, 2, 3)
            feats.append(g)
            prop.append(p[idx[k]])
        pred = st.forward(feats, torch.stack(prop))
        tgt = torch.stack([target[k][idx[k]] for k in range(len(members))])
        per_job = ((pred - tgt) ** 2).flatten(1).mean(1)  # each job's MSE, as mse_loss gives it alone
        opt.zero_grad(set_to_none=True)
        per_job.sum().backward()
        opt.step()
        sums += per_job.detach().cpu()
        batches += 1
    for k, j in enumerate(members):
        losses[j] = float(sums[k]) / max(1, batches)


def rollout(policy: BCPolicy, encoder: FeatureEncoder, envs: list, camera: str | None, seeds: list[int],
            video_episodes: int = 0, encode_batch: int = 32, action_fn=None,
            stop_at_success: bool = True) -> tuple[float, list[list[np.ndarray]]]:
    """Success rate of one policy over `seeds` (see `rollout_many`).

    `action_fn(proprio [B, P]) -> actions` replaces the policy (e.g. a random-action baseline).
    Returns the success rate and the frames of the first `video_episodes` episodes.
    """
    return rollout_many([(policy, camera)], encoder, envs, seeds, [video_episodes], encode_batch, action_fn,
                        stop_at_success)[0]


def rollout_many(jobs: list[tuple[BCPolicy | None, str | None]], encoder: FeatureEncoder, envs,
                 seeds: list[int], video_episodes: list[int] | None = None, encode_batch: int = 32,
                 action_fn=None, stop_at_success: bool = True) -> list[tuple[float, list[list[np.ndarray]]]]:
    """Every (policy, camera) job on every evaluation seed, `len(envs)` episodes in lockstep.

    `envs`: a list of envs of one task, or an `EnvPool` (the same episodes, stepped and rendered in
    worker processes). At each step the frames of all running episodes - whatever their job's camera
    or training seed - go through the encoder in one batched call (in chunks of `encode_batch`), then
    each job's policy acts on its own rows, on the features of each episode's last `history` frames.
    Any env renders any camera. `stop_at_success`: an episode ends at its first success
    (Franka-Kitchen); otherwise it runs to the horizon and the env's success at the last step counts
    (Meta-World, the authors' protocol). Returns per job (success rate, video frames of its first
    `video_episodes[j]` episodes).
    """
    from .envs.pool import EnvPool, _Envs

    pool = envs if isinstance(envs, EnvPool) else _Envs(list(envs))
    video_episodes = video_episodes or [0] * len(jobs)
    episodes = [(j, k, s) for j in range(len(jobs)) for k, s in enumerate(seeds)]
    successes: list[list[bool]] = [[] for _ in jobs]
    videos: list[list[list[np.ndarray]]] = [[] for _ in jobs]
    want_state = action_fn is None and not encoder.is_image
    for start in range(0, len(episodes), len(pool)):
        wave = episodes[start:start + len(pool)]
        frames = {i: [] for i, (j, k, _) in enumerate(wave) if k < video_episodes[j] and jobs[j][1] is not None}

        # the camera each episode renders: only where the encoder or a video needs the frame
        camera = [jobs[j][1] if (encoder.is_image and action_fn is None) or i in frames else None
                  for i, (j, _, _) in enumerate(wave)]
        obs = dict(enumerate(pool.reset([(i, s, camera[i], want_state) for i, (_, _, s) in enumerate(wave)])))
        alive = list(range(len(wave)))
        windows: dict[int, list[torch.Tensor]] = {}  # per episode: features of its last `history` frames
        while alive:
            for i in alive:
                if i in frames:
                    frames[i].append(obs[i].image)
            proprio = np.stack([obs[i].proprio for i in alive])
            if action_fn is not None:
                actions = action_fn(proprio)
            else:
                if encoder.is_image:
                    feats = encoder.encode(np.stack([obs[i].image for i in alive]), batch=encode_batch)
                else:
                    feats = encoder.vector_features(np.stack([obs[i].state for i in alive]))
                actions = None
                for j in sorted({wave[i][0] for i in alive}):
                    policy = jobs[j][0]
                    rows = [r for r, i in enumerate(alive) if wave[i][0] == j]
                    for r in rows:
                        w = windows.setdefault(alive[r], [feats[r]] * policy.history)  # the first frame fills it
                        w.append(feats[r])
                        del w[0]
                    a = policy.act(torch.stack([torch.stack(windows[alive[r]]) for r in rows]), proprio[rows])
                    if actions is None:
                        actions = np.zeros((len(alive), a.shape[1]), np.float32)
                    actions[rows] = a
            stepped = pool.step([(i, actions[r], camera[i], want_state) for r, i in enumerate(alive)],
                                stop_at_success)
            still = []
            for i, o in zip(alive, stepped, strict=True):
                obs[i] = o
                if not ((o.success and stop_at_success) or o.done):
                    still.append(i)
            alive = still
        for i, (j, _, _) in enumerate(wave):
            successes[j].append(obs[i].success)
            if i in frames:
                videos[j].append(frames[i])
    return [(float(np.mean(s)) if s else 0.0, v) for s, v in zip(successes, videos, strict=True)]
