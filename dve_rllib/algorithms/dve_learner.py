"""The learner side of L_CC, for any RLlib torch learner: the term, its switch, its metrics.

:class:`DVELearnerMixin` goes in front of an RLlib torch learner
(``DVEPPOTorchLearner(DVELearnerMixin, PPOTorchLearner)``,
``DVEIMPALATorchLearner(DVELearnerMixin, IMPALATorchLearner)``); the
learner's ``compute_loss_for_module`` returns ``self.add_cc_loss(...)`` of
its own loss. Whether L_CC is on is decided by the algorithm
(:class:`~dve_rllib.algorithms.dve_algorithm.DVEAlgorithmMixin`) and pushed
here with :meth:`set_cc_state`; ``always`` is on from the build. The
confusion/contribution metrics are logged whether L_CC is on or not.

It also times the phases of a learner update (``learners/__all_modules__/
dve_timers/<phase>_s``, seconds summed over one training iteration): the
learner connector pipeline (episodes to the train batch, GAE included), and
per minibatch the forward pass, the loss, the backward pass, the gradient
clipping and the optimizer step. ``benchmarks/throughput.py`` reads them.
Under ``torch_compile_learner`` only the connector is timed (a timer inside
the compiled step would break its graph).
"""

from __future__ import annotations

import time
from typing import Any

import torch
from ray.rllib.core.columns import Columns
from ray.rllib.utils.metrics import ALL_MODULES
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
# Learner-result keys (all modules) of the phase timers: (ALL_MODULES, DVE_TIMERS, phase + "_s").
DVE_TIMERS = "dve_timers"
LEARNER_PHASES = (
    "learner_connector",
    "minibatch_update",  # the next five together, per minibatch
    "forward",
    "loss",
    "backward",
    "gradient_clipping",
    "optimizer",
)


class DVELearnerMixin:
    """Adds k1 * E[log delta] + k2 * E[log sum rho^2] to a learner's loss when L_CC is on."""

    def build(self) -> None:
        super().build()
        self._cc_active = self.config.dve_cc_schedule == "always"
        self._cc_switch_env_step = 0 if self._cc_active else -1

    # --- phase timers ------------------------------------------------------------

    def _log_seconds(self, phase: str, seconds: float) -> None:
        self.metrics.log_value((ALL_MODULES, DVE_TIMERS, f"{phase}_s"), seconds, reduce="sum")

    def _make_batch_if_necessary(self, training_data):
        start = time.perf_counter()
        try:
            return super()._make_batch_if_necessary(training_data)
        finally:
            self._log_seconds("learner_connector", time.perf_counter() - start)

    def _uncompiled_update(self, batch, **kwargs):
        if self.config.torch_compile_learner:
            return super()._uncompiled_update(batch, **kwargs)
        start = time.perf_counter()
        self._timed_in_update = 0.0
        out = super()._uncompiled_update(batch, **kwargs)
        total = time.perf_counter() - start
        self._log_seconds("minibatch_update", total)
        # forward_train runs between the timed steps: the rest is the forward pass.
        self._log_seconds("forward", max(0.0, total - self._timed_in_update))
        return out

    def _timed_step(self, phase: str, step, *args, **kwargs):
        if self.config.torch_compile_learner:
            return step(*args, **kwargs)
        start = time.perf_counter()
        out = step(*args, **kwargs)
        elapsed = time.perf_counter() - start
        self._timed_in_update = getattr(self, "_timed_in_update", 0.0) + elapsed
        self._log_seconds(phase, elapsed)
        return out

    def compute_losses(self, **kwargs):
        return self._timed_step("loss", super().compute_losses, **kwargs)

    def compute_gradients(self, *args, **kwargs):
        return self._timed_step("backward", super().compute_gradients, *args, **kwargs)

    def postprocess_gradients(self, *args, **kwargs):
        return self._timed_step("gradient_clipping", super().postprocess_gradients, *args, **kwargs)

    def apply_gradients(self, *args, **kwargs):
        return self._timed_step("optimizer", super().apply_gradients, *args, **kwargs)

    def set_cc_state(self, active: bool, switch_env_step: int | None) -> None:
        self._cc_active = bool(active)
        self._cc_switch_env_step = -1 if switch_env_step is None else int(switch_env_step)

    def get_cc_state(self) -> tuple[bool, int]:
        return self._cc_active, self._cc_switch_env_step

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
