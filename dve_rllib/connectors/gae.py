"""GAE that keeps the value predictions V_old, and GAE on the values the rollout computed.

Both give the advantages and value targets of RLlib's ``GeneralAdvantageEstimation``
(its ``compute_value_targets``, standardisation and zero-padding) and leave
``Columns.VF_PREDS`` in the batch for ppo2's value clipping. RLlib's
``AddOneTsToEpisodesAndTruncate`` has appended a phantom step to every episode
chunk (loss mask False): its observation is s_T, its state the one after the last
real step, its value the bootstrap value V(s_T).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import tree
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
from ray.rllib.utils.torch_utils import convert_to_torch_tensor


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
            module_episodes = [e for e in episodes if e.module_id in (None, module_id)]
            lens = [len(e) for e in module_episodes]

            def unpad(column: Any, lens: list[int] = lens) -> np.ndarray:
                return unpad_data_if_necessary(lens, convert_to_numpy(column))

            values, device = self.values(module, module_batch, module_episodes, unpad)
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

    def values(self, module, module_batch, episodes, unpad) -> tuple[np.ndarray, Any]:
        """V of every step of ``episodes`` (phantom steps included), flat, and the device.

        Here: one value pass of the module over the batch (``compute_values``).
        """
        values_padded = module.compute_values(module_batch)
        return unpad(values_padded), values_padded.device


class GAEFromRolloutValues(GAEWithValuePredictions):
    """:class:`GAEWithValuePredictions` on the env runners' V(s_t): no value pass over the batch.

    Needs episodes sampled with ``model_config["values_from_rollout"]`` (the
    module's ``Columns.VF_PREDS`` in ``extra_model_outputs``). Only the bootstrap
    value of each episode chunk runs through the learner's module.
    """

    @override(GAEWithValuePredictions)
    def values(self, module, module_batch, episodes, unpad) -> tuple[np.ndarray, Any]:
        per_episode = []
        for episode in episodes:
            real_steps = len(episode) - 1  # minus the phantom step
            if Columns.VF_PREDS not in episode.extra_model_outputs:
                raise ValueError(
                    f"episode {episode.id_!r} has no {Columns.VF_PREDS!r} in its "
                    "extra_model_outputs: the env runners' module did not compute the "
                    "values; sample with model_config['values_from_rollout']=True "
                    "(PPO2Config, DVEPPOConfig: .training(values_from_rollout=True)) or use "
                    "values_from_rollout=False (a value pass on the learner)"
                )
            rollout = episode.get_extra_model_outputs(
                key=Columns.VF_PREDS, indices=slice(0, real_steps)
            )
            per_episode.append(np.asarray(rollout, dtype=np.float32).reshape(real_steps))
        bootstrap = convert_to_numpy(self.bootstrap_values(module, episodes))
        flat = []
        for rollout, tail in zip(per_episode, bootstrap, strict=True):
            flat += [rollout, tail.reshape(1)]
        return np.concatenate(flat), next(module.parameters()).device

    @staticmethod
    def bootstrap_values(module, episodes) -> Any:
        """V(last observation of each chunk | the state after its last real step), [num_chunks]."""
        observations = tree.map_structure(
            lambda *leaves: np.stack(leaves), *[e.get_observations(-1) for e in episodes]
        )
        device = next(module.parameters()).device
        if module.is_stateful():
            # The phantom step duplicates the last real step's STATE_OUT.
            states = tree.map_structure(
                lambda *leaves: np.stack(leaves),
                *[e.get_extra_model_outputs(key=Columns.STATE_OUT, indices=-1) for e in episodes],
            )
            batch = {
                Columns.OBS: tree.map_structure(lambda x: x[:, None], observations),
                Columns.STATE_IN: states,
                Columns.SEQ_LENS: np.ones(len(episodes), dtype=np.int32),
            }
            values = module.compute_values(convert_to_torch_tensor(batch, device=device))
            return values[:, 0]
        batch = {Columns.OBS: observations}
        return module.compute_values(convert_to_torch_tensor(batch, device=device))
