"""The training's data order and random states: a seeded, resumable sampler split over ranks, seeds, and the
random states a checkpoint carries so that a resumed run continues exactly."""

from __future__ import annotations

import random

import numpy as np
import torch
from torch.utils.data import Sampler


class ResumableSampler(Sampler[int]):
    """Seeded epoch order, split over ranks, that can start part-way through an epoch.

    The order of epoch ``e`` is ``randperm(len, seed + e)``; rank ``r`` of ``w`` takes every
    ``w``-th index from ``r``.  Only whole batches are kept (like ``drop_last``).
    """

    def __init__(self, length: int, batch_size: int, rank: int = 0, world_size: int = 1, seed: int = 0,
                 shuffle: bool = True):
        self.length, self.batch_size, self.rank, self.world_size = length, batch_size, rank, world_size
        self.seed, self.shuffle = seed, shuffle
        self.batches_per_epoch = (length // world_size) // batch_size
        self.epoch, self.start_batch, self.num_batches = 0, 0, self.batches_per_epoch

    def set_epoch(self, epoch: int, start_batch: int = 0, num_batches: int | None = None) -> None:
        self.epoch, self.start_batch = epoch, start_batch
        self.num_batches = self.batches_per_epoch if num_batches is None else min(num_batches, self.batches_per_epoch)

    def indices(self) -> list[int]:
        if self.shuffle:
            order = torch.randperm(self.length, generator=torch.Generator().manual_seed(self.seed + self.epoch))
        else:
            order = torch.arange(self.length)
        mine = order[: (self.length // self.world_size) * self.world_size][self.rank::self.world_size].tolist()
        return mine[self.start_batch * self.batch_size: self.num_batches * self.batch_size]

    def __iter__(self):
        return iter(self.indices())

    def __len__(self) -> int:
        return max(0, (self.num_batches - self.start_batch) * self.batch_size)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2 ** 32)
    torch.manual_seed(seed)


def rng_state() -> dict:
    """Random states of Python, NumPy and torch (CPU and CUDA) as checkpoint-safe values."""
    np_state = np.random.get_state()
    state = {"python": random.getstate(), "torch": torch.get_rng_state(),
             "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), int(np_state[2]),
                       int(np_state[3]), float(np_state[4])]}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    random.setstate(_as_tuple(state["python"]))
    torch.set_rng_state(state["torch"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _as_tuple(value):
    return tuple(_as_tuple(v) for v in value) if isinstance(value, (list, tuple)) else value


def seed_worker(worker_id: int) -> None:
    seed = torch.initial_seed() % 2 ** 32
    np.random.seed(seed)
    random.seed(seed)
