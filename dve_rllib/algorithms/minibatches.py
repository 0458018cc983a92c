"""ppo2's minibatches: each epoch, the train batch in exactly ``num_minibatches`` parts.

Per epoch (reshuffled, when asked, after the first) the batch's rows
(sequences of a zero-padded recurrent batch, else timesteps) split into
``num_minibatches`` contiguous parts of equal size +- 1, in place of RLlib's
cyclic iterator (why: docs/ppo2.md, "epochs and minibatches").
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from ray.rllib.core.columns import Columns
from ray.rllib.policy.sample_batch import MultiAgentBatch

from dve_rllib.rllib_private import slices_by_sequence


def split_bounds(length: int, parts: int) -> list[tuple[int, int]]:
    """[start, stop) of ``parts`` contiguous pieces of ``range(length)``, sizes equal +- 1.

    Fewer pieces when ``length < parts`` (no empty minibatch).
    """
    if parts < 1 or length < 1:
        raise ValueError(f"parts {parts} and length {length} must be >= 1")
    sizes = [len(piece) for piece in np.array_split(np.arange(length), min(parts, length))]
    stops = np.cumsum(sizes)
    return [(int(stop - size), int(stop)) for size, stop in zip(sizes, stops, strict=True)]


class Ppo2MinibatchIterator:
    """Yields ``num_epochs * num_minibatches`` MultiAgentBatches (see the module doc)."""

    def __init__(
        self,
        batch: MultiAgentBatch,
        *,
        num_epochs: int,
        num_minibatches: int,
        shuffle_batch_per_epoch: bool,
    ):
        self._batch = batch
        self._num_epochs = int(num_epochs)
        self._num_minibatches = int(num_minibatches)
        self._shuffle = bool(shuffle_batch_per_epoch)

    def __iter__(self) -> Iterator[MultiAgentBatch]:
        for epoch in range(self._num_epochs):
            if self._shuffle and epoch > 0:
                for module_batch in self._batch.policy_batches.values():
                    module_batch.shuffle()
            bounds = {
                module_id: split_bounds(_rows(module_batch), self._num_minibatches)
                for module_id, module_batch in self._batch.policy_batches.items()
            }
            for k in range(max(len(b) for b in bounds.values())):
                parts = {
                    module_id: self._batch.policy_batches[module_id][slice(*b[min(k, len(b) - 1)])]
                    for module_id, b in bounds.items()
                }
                yield MultiAgentBatch(parts, len(self._batch))


def _rows(module_batch) -> int:
    if slices_by_sequence(module_batch):
        return len(module_batch[Columns.SEQ_LENS])
    return len(module_batch)
