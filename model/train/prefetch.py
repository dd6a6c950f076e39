"""The next steps' triplets drawn in worker processes while the network trains on this one.

Drawing a step's triplets (augmentation, hidden-point removal, voxels, pairs) takes about as
long as the network's step, so on 2 cores one worker drawing ahead while the network trains cut
the median step on tables from 0.70 to 0.49 s (model/README.md, "A new category in 30
minutes"). The triplets of a step are a pure function of (seed, step) (triplets.py), so where
they are drawn changes nothing. Workers are spawned (not forked: the parent holds torch's and
Open3D's threads) and get the sampler once.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import Future, ProcessPoolExecutor

from model.train.triplets import Triplet, TripletSampler

_SAMPLER: TripletSampler | None = None  # the worker's copy


def _init(sampler: TripletSampler) -> None:
    global _SAMPLER
    import torch

    torch.set_num_threads(1)  # a worker draws data; the training process has the torch work
    _SAMPLER = sampler


def _draw(step: int, batch: int) -> list[Triplet]:
    assert _SAMPLER is not None  # set by _init in every worker
    return _SAMPLER.step(step, batch)


class Prefetch:
    """`get(step)` is sampler.step(step, batch); with workers > 0 the steps after it are
    already being drawn (`depth` per worker). Steps must be asked for in order."""

    def __init__(
        self, sampler: TripletSampler, batch: int, workers: int, first: int = 0, depth: int = 2
    ):
        """Workers start at once and draw from step `first`: their start-up (a few seconds)
        overlaps whatever the caller does before its first `get`."""
        self.sampler, self.batch, self.ahead = sampler, batch, workers * depth
        self.pending: dict[int, Future] = {}
        self.pool = None
        if workers:
            context = multiprocessing.get_context("spawn")
            self.pool = ProcessPoolExecutor(workers, context, _init, (sampler,))
            self._submit(first)

    def get(self, step: int) -> list[Triplet]:
        if self.pool is None:
            return self.sampler.step(step, self.batch)
        self._submit(step)
        return self.pending.pop(step).result()

    def wait(self, step: int) -> None:
        """Until step's triplets are drawn (they stay for `get`)."""
        if self.pool is not None:
            self._submit(step)
            self.pending[step].result()

    def _submit(self, step: int) -> None:
        assert self.pool is not None  # only with workers
        for s in range(step, step + self.ahead + 1):
            if s not in self.pending:
                self.pending[s] = self.pool.submit(_draw, s, self.batch)

    def close(self) -> None:
        """Stop the workers; steps drawn ahead are dropped."""
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool, self.pending = None, {}

    def __enter__(self) -> Prefetch:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
