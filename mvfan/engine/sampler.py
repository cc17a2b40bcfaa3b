"""Which frames each process trains on, step by step: one seeded order shared by every rank.

Epoch ``e`` visits the training frames in the permutation drawn from ``(seed, e)``. Optimizer step
``s`` of that epoch takes the global batch ``perm[s*B:(s+1)*B]`` (the last partial batch is
dropped); rank ``r`` of ``W`` takes the contiguous chunk ``r*B/W .. (r+1)*B/W`` of it and splits it
into micro-batches. So a single process with micro-batches of ``B/W`` frames sees exactly the
frames, in the same grouping, that ``W`` ranks see together, and resuming at step ``s`` needs no
loading of the frames skipped.
"""

from __future__ import annotations

from typing import Iterator, List

import numpy as np

from mvfan.errors import MvfanError

__all__ = ["TrainBatchSampler", "steps_per_epoch"]


def steps_per_epoch(num_frames: int, batch_size: int) -> int:
    return num_frames // batch_size


class TrainBatchSampler:
    """A DataLoader ``batch_sampler``: yields this rank's micro-batches (lists of frame indices).

    Args:
        num_frames: frames in the training split.
        batch_size: frames per optimizer step over all ranks.
        micro_batch_size: frames per forward pass (divides ``batch_size / world_size``).
        seed, epoch: pick the permutation.
        rank, world_size: this process's share.
        start_step: first optimizer step of the epoch to yield (resuming mid-epoch).
    """

    def __init__(self, num_frames: int, batch_size: int, micro_batch_size: int, *, seed: int, epoch: int,
                 rank: int = 0, world_size: int = 1, start_step: int = 0) -> None:
        if batch_size % world_size:
            raise MvfanError(f"train.batch_size {batch_size} must be a multiple of the number of processes {world_size}")
        per_rank = batch_size // world_size
        if per_rank % micro_batch_size:
            raise MvfanError(f"train.micro_batch_size {micro_batch_size} must divide the per-process batch {per_rank} "
                             f"(batch_size {batch_size} over {world_size} processes)")
        self.num_frames, self.batch_size, self.micro = num_frames, batch_size, micro_batch_size
        self.per_rank, self.rank = per_rank, rank
        self.steps = steps_per_epoch(num_frames, batch_size)
        self.start_step = start_step
        self.order = np.random.default_rng([seed, epoch]).permutation(num_frames)

    @property
    def micro_per_step(self) -> int:
        return self.per_rank // self.micro

    def __len__(self) -> int:
        return (self.steps - self.start_step) * self.micro_per_step

    def step_indices(self, step: int) -> List[int]:
        """This rank's frames of optimizer step ``step`` of the epoch."""
        g = self.order[step * self.batch_size : (step + 1) * self.batch_size]
        return [int(i) for i in g[self.rank * self.per_rank : (self.rank + 1) * self.per_rank]]

    def __iter__(self) -> Iterator[List[int]]:
        for step in range(self.start_step, self.steps):
            chunk = self.step_indices(step)
            for j in range(0, self.per_rank, self.micro):
                yield chunk[j : j + self.micro]
