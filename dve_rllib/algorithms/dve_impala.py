"""DVEIMPALAConfig and DVEIMPALA: asynchronous actor-learner training with the DVE critic and L_CC.

RLlib's new API stack has no A3C; its asynchronous actor-learner algorithms
are IMPALA and APPO. IMPALA stands in for the paper's "Dynamic A3C" (its
navigation experiments): env runners sample on their own and send episodes
to the learner, which trains an actor-critic on them without waiting for the
other runners, as A3C's workers do. What differs: A3C's workers compute
gradients themselves on their latest weights and apply them to shared
parameters; IMPALA's learner computes them centrally on batches from
several runners, whose policies may lag by a few updates, and corrects
that lag with V-trace (with no lag and lambda 1, V-trace's targets are
A3C's n-step returns). The critic is the DVE head and the loss adds the
same L_CC term, schedule and metrics as DVEPPO's.
"""

from __future__ import annotations

from ray.rllib.algorithms.impala import IMPALA, IMPALAConfig
from ray.rllib.utils.annotations import override

from dve_rllib.algorithms.dve_algorithm import DVEAlgorithmMixin
from dve_rllib.algorithms.dve_config import DVEConfigMixin


class DVEIMPALAConfig(DVEConfigMixin, IMPALAConfig):
    """IMPALAConfig + the DVE head and the confusion-contribution loss (``.dve(...)``)."""

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class or DVEIMPALA)

    @override(IMPALAConfig)
    def get_default_learner_class(self):
        from dve_rllib.algorithms.dve_learners import DVEIMPALATorchLearner

        return DVEIMPALATorchLearner


class DVEIMPALA(DVEAlgorithmMixin, IMPALA):
    """IMPALA whose learners add L_CC, switched on by the configured schedule."""

    @classmethod
    @override(IMPALA)
    def get_default_config(cls) -> DVEIMPALAConfig:
        return DVEIMPALAConfig()
