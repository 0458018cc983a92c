"""GAE that keeps the value predictions: RLlib's advantages and targets, plus V_old.

RLlib's ``GeneralAdvantageEstimation`` computes the value of every step of the
batch (the rollout's weights: PPO updates the learner only after the
connector ran), uses them for GAE and then drops them. ppo2's value clipping
needs exactly those values as V_old, so this piece computes the same
advantages and value targets (RLlib's own ``compute_value_targets``, the same
standardisation and zero-padding) and also puts ``Columns.VF_PREDS`` in the
batch, padded like the targets.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from ray.rllib.connectors.common.numpy_to_tensor import NumpyToTensor
from ray.rllib.connectors.learner.general_advantage_estimation import (
    GeneralAdvantageEstimation,
)
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.apis.value_function_api import ValueFunctionAPI
from ray.rllib.utils.annotations import override
from ray.rllib.utils.numpy import convert_to_numpy
from ray.rllib.utils.postprocessing.value_predictions import compute_value_targets
from ray.rllib.utils.postprocessing.zero_padding import (
    split_and_zero_pad_n_episodes,
    unpad_data_if_necessary,
)


class GAEWithValuePredictions(GeneralAdvantageEstimation):
    """``GeneralAdvantageEstimation`` that also leaves ``Columns.VF_PREDS`` (V_old) in the batch."""

    @override(GeneralAdvantageEstimation)
    def __call__(self, *, rl_module, episodes, batch: dict[str, Any], **kwargs):
        episodes = list(
            self.single_agent_episode_iterator(episodes, agents_that_stepped_only=False)
        )
        device = None
        results: dict[str, dict[str, np.ndarray]] = {}
        # `unwrapped()`: under data-parallel learners the modules are DDP wrappers.
        modules = rl_module.foreach_module(lambda _, module: module, return_dict=True)
        for module_id, module in modules.items():
            if module_id not in batch or not isinstance(module, ValueFunctionAPI):
                continue
            module_batch = batch[module_id]
            values_padded = module.compute_values(module_batch)
            device = values_padded.device
            lens = [len(e) for e in episodes if e.module_id in (None, module_id)]

            def unpad(column: Any, lens: list[int] = lens) -> np.ndarray:
                return unpad_data_if_necessary(lens, convert_to_numpy(column))

            values = unpad(values_padded)
            targets = compute_value_targets(
                values=values,
                rewards=unpad(module_batch[Columns.REWARDS]),
                terminateds=unpad(module_batch[Columns.TERMINATEDS]),
                truncateds=unpad(module_batch[Columns.TRUNCATEDS]),
                gamma=self.gamma,
                lambda_=self.lambda_,
            )
            advantages = targets - values
            # RLlib's standardisation over the train batch (ppo2 re-standardises
            # each minibatch in the loss when advantage_normalization="minibatch").
            advantages = (advantages - advantages.mean()) / max(1e-4, advantages.std())
            columns = {
                Columns.ADVANTAGES: advantages,
                Columns.VALUE_TARGETS: targets,
                Columns.VF_PREDS: values.astype(np.float32),
            }
            if module.is_stateful():
                max_seq_len = module.model_config["max_seq_len"]
                columns = {
                    key: np.stack(
                        split_and_zero_pad_n_episodes(
                            data, episode_lens=lens, max_seq_len=max_seq_len
                        ),
                        axis=0,
                    )
                    for key, data in columns.items()
                }
            results[module_id] = columns

        if self._numpy_to_tensor_connector is None:
            self._numpy_to_tensor_connector = NumpyToTensor(
                as_learner_connector=True, device=device
            )
        tensors = self._numpy_to_tensor_connector(
            rl_module=rl_module, batch=results, episodes=episodes
        )
        for module_id, columns in tensors.items():
            batch[module_id].update(columns)
        return batch
