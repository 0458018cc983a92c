"""DVEIMPALAConfig and DVEIMPALA: IMPALA with the DVE critic and L_CC.

IMPALA stands in for the paper's "Dynamic A3C" (RLlib's new API stack has no
A3C): docs/navigation.md says how the two differ.
"""

from __future__ import annotations

from ray.rllib.algorithms.impala import IMPALA, IMPALAConfig
from ray.rllib.utils.annotations import override

from dve_rllib.algorithms.dve_algorithm import DVEAlgorithmMixin
from dve_rllib.algorithms.dve_config import DVEConfigMixin
from dve_rllib.algorithms.dve_learners import DVEIMPALATorchLearner
from dve_rllib.checkpoint.signing import SignedCheckpointMixin


class DVEIMPALAConfig(DVEConfigMixin, IMPALAConfig):
    """IMPALAConfig + the DVE head and the confusion-contribution loss (``.dve(...)``)."""

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class or DVEIMPALA)

    @override(IMPALAConfig)
    def get_default_learner_class(self):
        return DVEIMPALATorchLearner


class DVEIMPALA(SignedCheckpointMixin, DVEAlgorithmMixin, IMPALA):
    """IMPALA whose learners add L_CC, switched on by the configured schedule; signed saves."""

    @classmethod
    @override(IMPALA)
    def get_default_config(cls) -> DVEIMPALAConfig:
        return DVEIMPALAConfig()
