"""The data order: disjoint across ranks, seeded, resumable exactly, independent of loader workers."""

from __future__ import annotations

import itertools

import numpy as np
import torch

from scr_ft.train.data import RankOrder, TrainStream, make_loader, shuffle_buffer_order

SIZES = [7, 5, 9, 3, 6]  # uneven shards, 30 rows


class IdRows:
    """A RowSource whose rows are their own (shard, row) address."""

    shard_sizes = SIZES

    def fetch(self, shard, rows):
        return [{"id": torch.tensor([shard, r])} for r in rows]


def to_gid(batch) -> list[int]:
    offsets = np.concatenate([[0], np.cumsum(SIZES)])
    return [int(offsets[s] + r) for s, r in batch["id"].tolist()]


def test_ranks_partition_every_epoch():
    for world in (1, 2, 3, 4):
        for epoch in (0, 1):
            parts = [RankOrder(SIZES, 7, r, world, buffer=4).epoch(epoch) for r in range(world)]
            joined = np.concatenate(parts)
            assert sorted(joined.tolist()) == list(range(30))  # every row once, no row on two ranks
            assert max(map(len, parts)) - min(map(len, parts)) <= 1


def test_seeded_and_reshuffled_per_epoch():
    a, b = RankOrder(SIZES, 1, 0, 1, 8), RankOrder(SIZES, 1, 0, 1, 8)
    assert (a.epoch(0) == b.epoch(0)).all()
    assert not (a.epoch(0) == a.epoch(1)).all()
    assert not (a.epoch(0) == RankOrder(SIZES, 2, 0, 1, 8).epoch(0)).all()


def test_shuffle_buffer_is_local():
    ids = np.arange(1000)
    out = shuffle_buffer_order(ids, 16, np.random.default_rng(0))
    assert sorted(out.tolist()) == ids.tolist()
    assert all(v < k + 16 for k, v in enumerate(out[:-16]))  # drawn from the next `buffer` items


def test_resume_starts_at_the_next_batch():
    full = TrainStream(IdRows(), lambda r: r, micro_batch=4, seed=3, rank=1, world_size=2, shuffle_buffer=5)
    batches = [to_gid(full.batch(b)) for b in range(12)]  # crosses epoch boundaries (15 rows per rank)
    for k in (1, 4, 7):
        resumed = TrainStream(IdRows(), lambda r: r, micro_batch=4, seed=3, rank=1, world_size=2,
                              start_sample=4 * k, shuffle_buffer=5)
        assert [to_gid(resumed.batch(b)) for b in range(12 - k)] == batches[k:]


def test_order_independent_of_loader_workers():
    def first(num_workers, start=0):
        stream = TrainStream(IdRows(), lambda r: r, micro_batch=3, seed=0, rank=0, world_size=1,
                             start_sample=start, shuffle_buffer=6)
        return [to_gid(b) for b in itertools.islice(iter(make_loader(stream, num_workers, False)), 9)]

    assert first(0) == first(2)
    assert first(0, start=6) == first(2, start=6) == first(0)[2:] + first(0, start=27)[:2]
