"""The learner side of L_CC, for any RLlib torch learner: the term, its switch, its metrics.

:class:`CCLossMixin` goes in front of an RLlib torch learner: its
``compute_loss_for_module`` is the base learner's loss plus L_CC when the
algorithm's schedule (pushed with :meth:`CCLossMixin.set_cc_state`) says so.
"""

from __future__ import annotations

from typing import Any

import torch
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.torch.torch_learner import TorchLearner
from ray.rllib.utils.annotations import override
from ray.rllib.utils.typing import ModuleID, TensorType

from dve_rllib.losses import confusion, confusion_contribution_loss, contribution, head_usage
from dve_rllib.models.columns import DVEColumns

# Learner-result keys (per module), shown in TensorBoard under learners/<module>/.
DVE_CONFUSION = "dve_confusion"
DVE_CONTRIBUTION = "dve_contribution"
DVE_CC_LOSS = "dve_cc_loss"
DVE_CC_ACTIVE = "dve_cc_active"
DVE_CC_SWITCH_ENV_STEP = "dve_cc_switch_env_step"
DVE_HEAD_USAGE = "dve_head_usage_{}"


class CCLossMixin:
    """Adds k1 * E[log delta] + k2 * E[log sum rho^2] to a learner's loss when L_CC is on.

    The confusion/contribution metrics are logged whether L_CC is on or not.
    """

    def build(self) -> None:
        super().build()
        # The schedule's state at step 0 ("always": on), from the config the
        # algorithm builds its own schedule from; the algorithm pushes every
        # later change. A learner (group) built without an algorithm gets the
        # same start.
        schedule = self.config.make_cc_schedule()
        self.set_cc_state(schedule.active, schedule.switch_env_step)

    def set_cc_state(self, active: bool, switch_env_step: int | None) -> None:
        """The schedule's decision: whether L_CC is on, and the env step it switched on."""
        self._cc_active = bool(active)
        self._cc_switch_env_step = -1 if switch_env_step is None else int(switch_env_step)

    def get_cc_state(self) -> tuple[bool, int]:
        return self._cc_active, self._cc_switch_env_step

    @override(TorchLearner)
    def compute_loss_for_module(
        self,
        *,
        module_id: ModuleID,
        config: Any,
        batch: dict[str, Any],
        fwd_out: dict[str, TensorType],
    ) -> TensorType:
        """The base learner's loss (``super()``) + L_CC when it is on."""
        loss = super().compute_loss_for_module(
            module_id=module_id, config=config, batch=batch, fwd_out=fwd_out
        )
        return self.add_cc_loss(module_id, config, batch, fwd_out, loss)

    def add_cc_loss(
        self,
        module_id: ModuleID,
        config: Any,
        batch: dict[str, Any],
        fwd_out: dict[str, TensorType],
        total_loss: TensorType,
    ) -> TensorType:
        """``total_loss`` + L_CC when it is on; logs the DVE metrics of ``fwd_out`` either way."""
        alpha = fwd_out.get(DVEColumns.ALPHA)
        if alpha is None:  # a module without a DVE head: the plain loss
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
