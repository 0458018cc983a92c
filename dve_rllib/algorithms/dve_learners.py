"""The DVE learners: a base learner with L_CC (``cc_loss.py``) and the phase timers."""

from __future__ import annotations

from ray.rllib.algorithms.impala.torch.impala_torch_learner import IMPALATorchLearner

from dve_rllib.algorithms.cc_loss import CCLossMixin
from dve_rllib.algorithms.phase_timers import PhaseTimersMixin
from dve_rllib.algorithms.ppo2_learner import PPO2TorchLearner


class DVEPPOTorchLearner(PhaseTimersMixin, CCLossMixin, PPO2TorchLearner):
    """ppo2's PPO loss + L_CC when it is on."""


class DVEIMPALATorchLearner(PhaseTimersMixin, CCLossMixin, IMPALATorchLearner):
    """IMPALA's V-trace actor-critic loss + L_CC when it is on."""
