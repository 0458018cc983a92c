"""The DVE PPO learner: RLlib's PPO loss + the confusion-contribution loss L_CC."""

from __future__ import annotations

from typing import Any

import torch
from ray.rllib.algorithms.ppo.torch.ppo_torch_learner import PPOTorchLearner
from ray.rllib.core.columns import Columns
from ray.rllib.utils.annotations import override
from ray.rllib.utils.typing import ModuleID, TensorType

from dve_rllib.losses import (
    confusion,
    confusion_contribution_loss,
    contribution,
    head_usage,
)
from dve_rllib.models.columns import DVEColumns

# Learner-result keys (per module), shown in TensorBoard under learners/<module>/.
DVE_CONFUSION = "dve_confusion"
DVE_CONTRIBUTION = "dve_contribution"
DVE_CC_LOSS = "dve_cc_loss"
DVE_CC_ACTIVE = "dve_cc_active"
DVE_CC_SWITCH_ENV_STEP = "dve_cc_switch_env_step"
DVE_HEAD_USAGE = "dve_head_usage_{}"


class DVEPPOTorchLearner(PPOTorchLearner):
    """PPO torch learner that adds k1 * E[log delta] + k2 * E[log sum rho^2] when on.

    Whether L_CC is on is decided by the algorithm (``DVEPPO``), which owns the
    schedule and its checkpointed state, and pushed here with
    :meth:`set_cc_state` before updates; ``always`` is on from the build.
    The confusion/contribution metrics are logged whether L_CC is on or not.
    """

    @override(PPOTorchLearner)
    def build(self) -> None:
        super().build()
        self._cc_active = self.config.dve_cc_schedule == "always"
        self._cc_switch_env_step = 0 if self._cc_active else -1

    def set_cc_state(self, active: bool, switch_env_step: int | None) -> None:
        self._cc_active = bool(active)
        self._cc_switch_env_step = -1 if switch_env_step is None else int(switch_env_step)

    def get_cc_state(self) -> tuple[bool, int]:
        return self._cc_active, self._cc_switch_env_step

    @override(PPOTorchLearner)
    def compute_loss_for_module(
        self,
        *,
        module_id: ModuleID,
        config: Any,
        batch: dict[str, Any],
        fwd_out: dict[str, TensorType],
    ) -> TensorType:
        total_loss = super().compute_loss_for_module(
            module_id=module_id, config=config, batch=batch, fwd_out=fwd_out
        )
        alpha = fwd_out.get(DVEColumns.ALPHA)
        if alpha is None:  # a module without a DVE head: plain PPO
            return total_loss

        mask = batch.get(Columns.LOSS_MASK)
        if mask is None:
            mask = torch.ones(alpha.shape[:-1], dtype=torch.bool, device=alpha.device)
        if alpha.dim() == 2:
            # No time axis (module without LSTM): the shuffled minibatch is one
            # pseudo-trajectory, so the contribution term balances heads over it.
            alpha, mask = alpha.unsqueeze(0), mask.unsqueeze(0)
        mask = mask.bool()

        cc_loss = confusion_contribution_loss(alpha, mask, k1=config.dve_k1, k2=config.dve_k2)
        if self._cc_active:
            total_loss = total_loss + cc_loss

        with torch.no_grad():
            num_valid = mask.sum().clamp(min=1)
            rows = mask.any(dim=-1)
            rho_sq = contribution(alpha, mask).square().sum(dim=-1)
            metrics = {
                DVE_CONFUSION: (confusion(alpha) * mask).sum() / num_valid,
                DVE_CONTRIBUTION: rho_sq[rows].mean() if bool(rows.any()) else rho_sq.new_zeros(()),
                DVE_CC_LOSS: cc_loss.detach(),
                DVE_CC_ACTIVE: float(self._cc_active),
                DVE_CC_SWITCH_ENV_STEP: self._cc_switch_env_step,
            }
            for head, share in enumerate(head_usage(alpha, mask)):
                metrics[DVE_HEAD_USAGE.format(head)] = share
        self.metrics.log_dict(metrics, key=module_id, window=1)
        return total_loss
