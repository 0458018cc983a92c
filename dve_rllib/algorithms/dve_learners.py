"""The DVE learners: a base learner's loss + L_CC, and the phase timers.

Both add L_CC the same way: ``compute_loss_for_module`` is the base learner's
loss (``super()``) passed through :meth:`CCLossMixin.add_cc_loss` (the term,
its switch and its metrics, ``cc_loss.py``); :class:`PhaseTimersMixin`
(``phase_timers.py``) times the update.

- :class:`DVEPPOTorchLearner`: on :class:`PPO2TorchLearner` (ppo2's PPO loss).
- :class:`DVEIMPALATorchLearner`: on RLlib's ``IMPALATorchLearner`` (V-trace).
"""

from __future__ import annotations

from typing import Any

from ray.rllib.algorithms.impala.torch.impala_torch_learner import IMPALATorchLearner
from ray.rllib.utils.annotations import override
from ray.rllib.utils.typing import ModuleID, TensorType

from dve_rllib.algorithms.cc_loss import CCLossMixin
from dve_rllib.algorithms.phase_timers import PhaseTimersMixin
from dve_rllib.algorithms.ppo2_learner import PPO2TorchLearner


class DVEPPOTorchLearner(PhaseTimersMixin, CCLossMixin, PPO2TorchLearner):
    """ppo2's PPO loss + L_CC when it is on."""

    @override(PPO2TorchLearner)
    def compute_loss_for_module(
        self,
        *,
        module_id: ModuleID,
        config: Any,
        batch: dict[str, Any],
        fwd_out: dict[str, TensorType],
    ) -> TensorType:
        loss = super().compute_loss_for_module(
            module_id=module_id, config=config, batch=batch, fwd_out=fwd_out
        )
        return self.add_cc_loss(module_id, config, batch, fwd_out, loss)


class DVEIMPALATorchLearner(PhaseTimersMixin, CCLossMixin, IMPALATorchLearner):
    """IMPALA's V-trace actor-critic loss + L_CC when it is on."""

    @override(IMPALATorchLearner)
    def compute_loss_for_module(
        self,
        *,
        module_id: ModuleID,
        config: Any,
        batch: dict[str, Any],
        fwd_out: dict[str, TensorType],
    ) -> TensorType:
        loss = super().compute_loss_for_module(
            module_id=module_id, config=config, batch=batch, fwd_out=fwd_out
        )
        return self.add_cc_loss(module_id, config, batch, fwd_out, loss)
