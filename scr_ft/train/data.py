"""Streaming training data: an order that is a pure function of (seed, epoch, rank), read lazily.

Each epoch the shards are permuted with the seed, the concatenated row stream is cut into one
contiguous slice per rank (so a rank reads only ~1/world of the shards, and no row goes to two
ranks), and each slice passes a seeded shuffle buffer. The buffer runs over row *ids*, not
decoded rows, so the whole order can be recomputed cheaply; the data position saved in a
checkpoint is just "samples consumed by this rank", and resuming starts exactly at the next batch
without replaying or skipping any. Rows are then fetched by id from the few shards the buffer
currently spans.

Loader workers split batches, not rows: worker j of W builds batches j, j+W, j+2W, ... of the
rank's stream, and the DataLoader's round-robin over workers returns them in order. The order is
therefore independent of --num-workers.
"""

from __future__ import annotations

import functools
import os
from collections import OrderedDict
from collections.abc import Callable, Iterator
from typing import Any, Protocol

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info


class RowSource(Protocol):
    """Rows addressed by (shard, row); `shard_sizes[i]` rows in shard i."""

    shard_sizes: list[int]

    def fetch(self, shard: int, rows: list[int]) -> list[dict[str, Any]]: ...


def shuffle_buffer_order(ids: np.ndarray, buffer: int, rng: np.random.Generator) -> np.ndarray:
    """Reservoir-style shuffle: the k-th output is drawn from the next `buffer` items in stream order."""
    n = len(ids)
    if n <= buffer:
        return ids[rng.permutation(n)]
    out = np.empty(n, dtype=ids.dtype)
    buf = ids[:buffer].copy()
    picks = rng.integers(0, buffer, size=n - buffer)
    for k in range(n - buffer):  # ints only: ~0.3 s per million rows, once per epoch
        j = picks[k]
        out[k] = buf[j]
        buf[j] = ids[buffer + k]
    out[n - buffer :] = buf[rng.permutation(buffer)]
    return out


class RankOrder:
    """The infinite sample order of one rank: epoch after epoch, global row ids."""

    def __init__(self, shard_sizes: list[int], seed: int, rank: int, world_size: int, buffer: int):
        self.offsets = np.concatenate([[0], np.cumsum(shard_sizes)]).astype(np.int64)
        self.total = int(self.offsets[-1])
        self.seed, self.rank, self.world_size, self.buffer = seed, rank, world_size, buffer
        self.start = rank * self.total // world_size
        self.length = (rank + 1) * self.total // world_size - self.start
        if self.length == 0:
            raise ValueError(f"{self.total} rows cannot feed {world_size} processes: each needs at least one")
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()

    def epoch(self, e: int) -> np.ndarray:
        if e not in self._cache:
            sizes = np.diff(self.offsets)
            perm = np.random.default_rng([self.seed, e]).permutation(len(sizes))  # same on every rank
            stream = np.concatenate([np.arange(self.offsets[s], self.offsets[s] + sizes[s]) for s in perm])
            mine = stream[self.start : self.start + self.length]
            rng = np.random.default_rng([self.seed, e, self.rank, 1])
            self._cache[e] = shuffle_buffer_order(mine, self.buffer, rng)
            while len(self._cache) > 2:
                self._cache.popitem(last=False)
        return self._cache[e]

    def ids(self, first: int, count: int) -> np.ndarray:
        """Global row ids of samples [first, first+count) of this rank's infinite stream."""
        out = []
        while count > 0:
            e, off = divmod(first, self.length)
            take = min(count, self.length - off)
            out.append(self.epoch(e)[off : off + take])
            first, count = first + take, count - take
        return np.concatenate(out)

    def locate(self, gid: int) -> tuple[int, int]:
        shard = int(np.searchsorted(self.offsets, gid, side="right") - 1)
        return shard, int(gid - self.offsets[shard])


class TrainStream(IterableDataset):
    """Yields collated micro-batches of one rank, starting at sample `start_sample`."""

    def __init__(
        self,
        source: RowSource,
        transform: Callable[[dict[str, Any]], dict[str, torch.Tensor]],
        micro_batch: int,
        seed: int,
        rank: int,
        world_size: int,
        start_sample: int = 0,
        shuffle_buffer: int = 4096,
    ):
        self.source, self.transform = source, transform
        self.micro_batch, self.start_sample = micro_batch, start_sample
        self.order = RankOrder(source.shard_sizes, seed, rank, world_size, shuffle_buffer)

    def batch(self, b: int) -> dict[str, torch.Tensor]:
        """Micro-batch number b (counted from start_sample) of this rank."""
        gids = self.order.ids(self.start_sample + b * self.micro_batch, self.micro_batch)
        located = [self.order.locate(int(g)) for g in gids]
        by_shard: dict[int, list[int]] = {}
        for shard, row in located:
            by_shard.setdefault(shard, []).append(row)
        fetched = {s: dict(zip(rows, self.source.fetch(s, rows))) for s, rows in by_shard.items()}
        samples = [self.transform(fetched[s][r]) for s, r in located]
        return {k: torch.stack([x[k] for x in samples]) for k in samples[0]}

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info else (0, 1)
        b = worker
        while True:
            yield self.batch(b)
            b += workers


def _end_with(parent: int, worker_id: int) -> None:
    from ..lock import die_with_parent

    # torch's own check of the parent runs only between batches: a worker inside a long read
    # (a stalled remote shard) would outlive a kill -9 of its rank by as long as the read takes
    die_with_parent(parent)


def make_loader(stream: TrainStream, num_workers: int, pin_memory: bool) -> DataLoader:
    # batch_size=None: the stream already yields whole batches, so the loader only adds workers.
    return DataLoader(
        stream,
        batch_size=None,
        num_workers=num_workers,
        pin_memory=pin_memory,
        prefetch_factor=4 if num_workers else None,
        persistent_workers=False,
        worker_init_fn=functools.partial(_end_with, os.getpid()) if num_workers else None,
    )


class ShardLRU:
    """Keep the last few opened shards; correctness never depends on a hit, only speed."""

    def __init__(self, open_fn: Callable[[int], Any], size: int = 4):
        self.open_fn, self.size = open_fn, size
        self._items: OrderedDict[int, Any] = OrderedDict()

    def get(self, shard: int) -> Any:
        if shard in self._items:
            self._items.move_to_end(shard)
        else:
            self._items[shard] = self.open_fn(shard)
            while len(self._items) > self.size:
                self._items.popitem(last=False)
        return self._items[shard]
