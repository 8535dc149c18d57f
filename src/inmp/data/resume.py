"""A training data order that survives ``kill -9``: exact resume mid-epoch (issue 11).

``ResumableSampler`` is a ``DistributedSampler`` (also on one process: ``num_replicas=1``):
epoch ``e``'s order is a permutation drawn from ``seed + e`` alone, never from the history of a
generator, so it can be rebuilt after a restart. ``ResumableDataLoader`` is what Lightning
checkpoints (it calls ``state_dict`` / ``load_state_dict`` of a loader that has them): the
epoch and the number of batches the *trainer* completed in it. They are read from the
trainer's progress, not counted here, because Lightning fetches one batch ahead of training
(and worker processes further ahead): a count of yielded batches would skip one on resume.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

from torch.utils.data import DataLoader, DistributedSampler


class ResumableSampler(DistributedSampler):
    """Per-epoch seeded order (``set_epoch``) that can start at a sample offset once."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._skip = 0

    def resume_at(self, epoch: int, samples: int) -> None:
        """The next ``__iter__`` is epoch ``epoch`` without its first ``samples`` (this rank's)."""
        self.set_epoch(epoch)
        self._skip = int(samples)

    def __iter__(self) -> Iterator[int]:
        indices = list(super().__iter__())
        skip, self._skip = self._skip, 0
        return iter(indices[skip:])


class ResumableDataLoader(DataLoader):
    """A DataLoader over a ``ResumableSampler`` whose position Lightning saves in checkpoints.

    progress: ``() -> (epoch, batches completed in it)`` of the training loop."""

    def __init__(self, *args: Any, progress: Callable[[], tuple[int, int]], **kwargs: Any) -> None:
        self._progress = progress
        super().__init__(*args, **kwargs)
        if not isinstance(self.sampler, ResumableSampler):
            raise TypeError("ResumableDataLoader needs sampler=ResumableSampler(...)")

    def state_dict(self) -> dict[str, int]:
        epoch, batches = self._progress()
        return {"epoch": int(epoch), "batches": int(batches)}

    def load_state_dict(self, state: dict[str, int]) -> None:
        epoch, batches = int(state["epoch"]), int(state["batches"])
        if batches >= len(self):  # saved at the end of an epoch: the next one starts afresh
            epoch, batches = epoch + 1, 0
        self.sampler.resume_at(epoch, batches * int(self.batch_size))
