"""RLlib connector pieces of the project: ppo2's reward normalisation, GAE with V_old, padding.

* :class:`NormalizeRewards` (env runner, env-to-module): VecNormalize's reward
  scaling, computed step by step as the env runner samples and recorded in
  each episode; the raw rewards stay in the episode for every reported return.
* :class:`UseNormalizedRewards` (learner, first piece): trains on the recorded
  normalised rewards.
* :class:`GAEWithValuePredictions` (learner, in place of RLlib's
  ``GeneralAdvantageEstimation``): the same advantages and value targets, and
  the value predictions V_old kept in the batch for ppo2's value clipping.
* :class:`GAEFromRolloutValues` (learner, DVEPPO's default): the same, on the
  values the env runners computed while sampling (no value pass).
* :class:`SetAsideObservations` and :class:`PutBackObservations` (learner,
  around RLlib's zero padding, every DVE algorithm): a recurrent batch's
  observations skip RLlib's two copies of the padding; the batch is the same.
"""

from dve_rllib.connectors.gae import GAEFromRolloutValues, GAEWithValuePredictions
from dve_rllib.connectors.observation_padding import PutBackObservations, SetAsideObservations
from dve_rllib.connectors.reward_normalization import NormalizeRewards, UseNormalizedRewards

__all__ = [
    "GAEFromRolloutValues",
    "GAEWithValuePredictions",
    "NormalizeRewards",
    "PutBackObservations",
    "SetAsideObservations",
    "UseNormalizedRewards",
]
