"""PPO2TorchLearner: RLlib's PPO torch learner with ppo2's loss, minibatches and Adam epsilon.

The learner of :class:`~dve_rllib.algorithms.ppo2.PPO2Config` (the paper's
baseline, no DVE); ``DVEPPOTorchLearner`` adds L_CC to its loss.
"""

from __future__ import annotations

from typing import Any

import torch
from ray.rllib.algorithms.ppo.ppo import (
    LEARNER_RESULTS_KL_KEY,
    LEARNER_RESULTS_VF_EXPLAINED_VAR_KEY,
    LEARNER_RESULTS_VF_LOSS_UNCLIPPED_KEY,
)
from ray.rllib.algorithms.ppo.torch.ppo_torch_learner import PPOTorchLearner
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.learner import ENTROPY_KEY, POLICY_LOSS_KEY, VF_LOSS_KEY
from ray.rllib.core.learner.torch.torch_learner import TorchLearner
from ray.rllib.utils.annotations import override
from ray.rllib.utils.minibatch_utils import MiniBatchCyclicIterator
from ray.rllib.utils.torch_utils import explained_variance
from ray.rllib.utils.typing import ModuleID, TensorType

from dve_rllib import rllib_private
from dve_rllib.algorithms.minibatches import Ppo2MinibatchIterator
from dve_rllib.connectors import (
    GAEFromRolloutValues,
    GAEWithValuePredictions,
    UseNormalizedRewards,
)
from dve_rllib.ppo_losses import clipped_surrogate, normalize_advantages, value_loss


class PPO2TorchLearner(PPOTorchLearner):
    """PPO torch learner with ppo2's loss details (the options of :class:`PPO2Config`).

    With ``value_clipping="rllib"`` and ``advantage_normalization="batch"`` the
    loss is RLlib's ``PPOTorchLearner`` loss exactly (tested). The learner
    pipeline's GAE piece keeps V_old for ppo2's value clipping; with
    ``reward_normalization`` it trains on the env runners' normalised rewards.
    """

    @override(PPOTorchLearner)
    def build(self) -> None:
        super().build()
        # RLlib's PPO learner appends its GAE piece in build (after the config's
        # learner connector is built), so the swap happens here too.
        pipeline = rllib_private.learner_connector(self)
        if pipeline is not None and self.config.add_default_connectors_to_learner_pipeline:
            pipeline.remove("GeneralAdvantageEstimation")
            gae = (
                GAEFromRolloutValues if self.config.values_from_rollout else GAEWithValuePredictions
            )
            pipeline.append(gae(gamma=self.config.gamma, lambda_=self.config.lambda_))
            if self.config.reward_normalization:
                # Before PPO's AddOneTsToEpisodesAndTruncate, on the chunks as sampled.
                pipeline.prepend(UseNormalizedRewards())

    # A private Learner hook (rllib_private.py): where RLlib turns the train batch
    # into minibatches.
    @override(PPOTorchLearner)
    def _create_iterator_if_necessary(
        self,
        *,
        training_data,
        num_epochs: int = 1,
        minibatch_size: int | None = None,
        shuffle_batch_per_epoch: bool = False,
        **kwargs,
    ):
        """RLlib's batch preparation, then ppo2's minibatches (``minibatches.py``)."""
        iterator = super()._create_iterator_if_necessary(
            training_data=training_data,
            num_epochs=num_epochs,
            minibatch_size=minibatch_size,
            shuffle_batch_per_epoch=shuffle_batch_per_epoch,
            **kwargs,
        )
        if (
            training_data.episodes is None  # a ready batch has no phantom steps: RLlib's way
            or not minibatch_size
            or not isinstance(iterator, MiniBatchCyclicIterator)
        ):
            return iterator
        return Ppo2MinibatchIterator(
            rllib_private.iterator_batch(iterator),
            num_epochs=num_epochs,
            num_minibatches=max(
                1, round(self.config.train_batch_size_per_learner / minibatch_size)
            ),
            # As RLlib's iterator gets it: one epoch needs no reshuffle.
            shuffle_batch_per_epoch=shuffle_batch_per_epoch and num_epochs > 1,
        )

    @override(TorchLearner)
    def configure_optimizers_for_module(self, module_id: ModuleID, config: Any = None) -> None:
        # TorchLearner's default with Adam's epsilon made a setting (ppo2: 1e-5).
        params = self.get_parameters(self.module[module_id])
        self.register_optimizer(
            module_id=module_id,
            optimizer=torch.optim.Adam(params, eps=config.adam_epsilon),
            params=params,
            lr_or_lr_schedule=config.lr,
        )

    @override(PPOTorchLearner)
    def compute_loss_for_module(
        self,
        *,
        module_id: ModuleID,
        config: Any,
        batch: dict[str, Any],
        fwd_out: dict[str, TensorType],
    ) -> TensorType:
        """RLlib's PPO loss, with the value loss and advantage normalisation of the config."""
        module = self.module[module_id].unwrapped()
        mask = batch.get(Columns.LOSS_MASK)
        if mask is not None:
            mask = mask.bool()
            num_valid = mask.sum()

            def masked_mean(data: torch.Tensor) -> torch.Tensor:
                return data[mask].sum() / num_valid
        else:
            masked_mean = torch.mean

        curr_dist = module.get_train_action_dist_cls().from_logits(
            fwd_out[Columns.ACTION_DIST_INPUTS]
        )
        logp_ratio = torch.exp(curr_dist.logp(batch[Columns.ACTIONS]) - batch[Columns.ACTION_LOGP])
        advantages = batch[Columns.ADVANTAGES]
        if config.advantage_normalization == "minibatch":
            advantages = normalize_advantages(advantages, mask)
        surrogate = clipped_surrogate(advantages, logp_ratio, config.clip_param)

        if config.use_kl_loss:
            prev_dist = module.get_exploration_action_dist_cls().from_logits(
                batch[Columns.ACTION_DIST_INPUTS]
            )
            mean_kl = masked_mean(prev_dist.kl(curr_dist))
        else:
            mean_kl = torch.tensor(0.0, device=logp_ratio.device)

        entropy = curr_dist.entropy()
        if config.use_critic:
            values = module.compute_values(batch, embeddings=fwd_out.get(Columns.EMBEDDINGS))
            targets = batch[Columns.VALUE_TARGETS]
            clip = config.clip_param if config.value_clipping == "ppo2" else config.vf_clip_param
            vf_loss = value_loss(
                values,
                targets,
                mode=config.value_clipping,
                clip=clip,
                old_values=batch.get(Columns.VF_PREDS),
            )
            vf_unclipped = (values - targets).square()
        else:
            values = vf_loss = vf_unclipped = torch.tensor(0.0, device=logp_ratio.device)

        entropy_coeff = self.entropy_coeff_schedulers_per_module[module_id].get_current_value()
        total_loss = masked_mean(
            -surrogate + config.vf_loss_coeff * vf_loss - entropy_coeff * entropy
        )
        if config.use_kl_loss:
            total_loss = total_loss + self.curr_kl_coeffs_per_module[module_id] * mean_kl

        self.metrics.log_dict(
            {
                POLICY_LOSS_KEY: -masked_mean(surrogate),
                VF_LOSS_KEY: masked_mean(vf_loss) if config.use_critic else vf_loss,
                LEARNER_RESULTS_VF_LOSS_UNCLIPPED_KEY: (
                    masked_mean(vf_unclipped) if config.use_critic else vf_unclipped
                ),
                LEARNER_RESULTS_VF_EXPLAINED_VAR_KEY: explained_variance(
                    batch[Columns.VALUE_TARGETS], values
                ),
                ENTROPY_KEY: masked_mean(entropy),
                LEARNER_RESULTS_KL_KEY: mean_kl,
            },
            key=module_id,
            window=1,
        )
        return total_loss
