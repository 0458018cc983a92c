"""Zero-padding of a recurrent train batch's observations without copying the padding.

:class:`SetAsideObservations` (before RLlib's ``AddTimeDimToBatchAndZeroPad``)
moves each observation to a stash in ``shared_data`` and leaves its 1-based step
index in the batch (padding is index 0); :class:`PutBackObservations` (after
``BatchIndividualItems``) writes the valid steps into a ``np.zeros`` [B, T, ...]
array through those indices. The batch equals RLlib's (docs/model.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import tree
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule
from ray.rllib.core.rl_module.rl_module import RLModule
from ray.rllib.utils.annotations import override
from ray.rllib.utils.postprocessing.zero_padding import BatchedNdArray

#: shared_data key: the set-aside observation leaves, each a list of [n, ...] arrays.
_STASH = "dve_set_aside_observations"


def _single_module(rl_module: RLModule) -> RLModule | None:
    """The one RLModule of a single-agent learner (its MultiRLModule holds one), else None."""
    if not isinstance(rl_module, MultiRLModule):
        return rl_module
    return next(iter(rl_module.values())) if len(rl_module) == 1 else None


class SetAsideObservations(ConnectorV2):
    """Observations to a stash, their step indices (1-based) into the batch in their place."""

    @override(ConnectorV2)
    def __call__(
        self,
        *,
        rl_module: RLModule,
        batch: dict[str, Any],
        episodes: list,
        explore: bool | None = None,
        shared_data: dict | None = None,
        **kwargs,
    ) -> Any:
        module = _single_module(rl_module)
        # Multi-agent batches (keys (eps_id, agent_id, module_id)) and
        # stateless modules (no padding) keep RLlib's path.
        if shared_data is None or module is None or not module.is_stateful():
            return batch
        observations = batch.get(Columns.OBS, {})
        if not observations or any(len(key) != 1 for key in observations):
            return batch
        stash: list[list[np.ndarray]] | None = None  # per leaf (flattened obs structure)
        total = 0
        for items in observations.values():
            for i, item in enumerate(items):
                leaves = tree.flatten(item)
                batched = isinstance(leaves[0], BatchedNdArray)
                n = len(leaves[0]) if batched else 1
                if stash is None:
                    stash = [[] for _ in leaves]
                for store, leaf in zip(stash, leaves, strict=True):
                    store.append(np.asarray(leaf) if batched else np.asarray(leaf)[None])
                index = np.arange(total + 1, total + n + 1, dtype=np.int64)
                index = BatchedNdArray(index) if batched else index[0]
                items[i] = tree.unflatten_as(item, [index] * len(leaves))
                total += n
        if stash is not None:
            shared_data[_STASH] = stash
        return batch


class PutBackObservations(ConnectorV2):
    """The stashed observations back into the batched, zero-padded [B, T, ...] layout."""

    @override(ConnectorV2)
    def __call__(
        self,
        *,
        rl_module: RLModule,
        batch: dict[str, Any],
        episodes: list,
        explore: bool | None = None,
        shared_data: dict | None = None,
        **kwargs,
    ) -> Any:
        stash = None if shared_data is None else shared_data.pop(_STASH, None)
        if stash is None:
            return batch
        packed = [np.concatenate(arrays) for arrays in stash]
        for module_batch in _module_batches(batch):
            indices = tree.flatten(module_batch[Columns.OBS])
            leaves = []
            for values, index in zip(packed, indices, strict=True):
                index = np.asarray(index)
                full = np.zeros(index.shape + values.shape[1:], values.dtype)
                valid = index > 0
                full[valid] = values[index[valid] - 1]
                leaves.append(full)
            module_batch[Columns.OBS] = tree.unflatten_as(module_batch[Columns.OBS], leaves)
        return batch


def _module_batches(batch: dict[str, Any]):
    """The per-module column dicts holding set-aside observations."""
    if Columns.OBS in batch:
        yield batch
        return
    for value in batch.values():
        if isinstance(value, dict) and Columns.OBS in value:
            yield value
