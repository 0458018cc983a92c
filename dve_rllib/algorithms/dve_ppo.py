"""DVEPPOConfig and DVEPPO: PPO (ppo2's details) with the DVE critic and the L_CC schedule.

``DVEPPOConfig`` is a :class:`~dve_rllib.algorithms.ppo2.PPO2Config` (RLlib's
PPOConfig + ppo2's loss options, the paper's baseline) with the DVE options of
:class:`~dve_rllib.algorithms.dve_config.DVEConfigMixin` (all named ``dve_*``,
set with ``.dve(...)``); everything else is RLlib's own configuration. Its
default RLModule is picked per env (:mod:`dve_rllib.models.spec`: IMPALA CNN-LSTM
for frames, MLP-LSTM for vectors, SAVN's model on NavigationEnv) and its learner is
:class:`~dve_rllib.algorithms.dve_learners.DVEPPOTorchLearner`.

Three variants, as in the paper (``dve_rllib.variants``):

- PPO baseline: ``.dve(dve_value_head="scalar")`` (N_b = 1, L_CC off).
- DVE: ``.dve(dve_value_head="dve", dve_num_heads=N_b)``, ``dve_cc_schedule="off"``.
- Sparse DVE: DVE + ``dve_cc_schedule`` in ``"always" | "after" | "plateau"``.
"""

from __future__ import annotations

from ray.rllib.algorithms.ppo import PPO
from ray.rllib.utils.annotations import override

from dve_rllib.algorithms.dve_algorithm import DVEAlgorithmMixin
from dve_rllib.algorithms.dve_config import DVEConfigMixin
from dve_rllib.algorithms.dve_learners import DVEPPOTorchLearner
from dve_rllib.algorithms.ppo2 import PPO2Config
from dve_rllib.checkpoint.signing import SignedCheckpointMixin


class DVEPPOConfig(DVEConfigMixin, PPO2Config):
    """PPO2Config + the DVE head and the confusion-contribution loss.

    Example::

        config = (
            DVEPPOConfig()
            .environment("procgen", env_config={"env_name": "plunder"})
            .dve(dve_num_heads=3, dve_k1=0.1, dve_k2=1.0, dve_cc_schedule="after",
                 dve_cc_after_env_steps=50_000_000)
        )
    """

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class or DVEPPO)

    @override(PPO2Config)
    def get_default_learner_class(self):
        return DVEPPOTorchLearner


class DVEPPO(SignedCheckpointMixin, DVEAlgorithmMixin, PPO):
    """PPO whose learners add L_CC, switched on by the configured schedule; signed saves."""

    @classmethod
    @override(PPO)
    def get_default_config(cls) -> DVEPPOConfig:
        return DVEPPOConfig()
