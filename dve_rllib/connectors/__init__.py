"""RLlib connector pieces of the project: ppo2's reward normalisation and GAE with V_old.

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
"""

from dve_rllib.connectors.gae import GAEFromRolloutValues, GAEWithValuePredictions
from dve_rllib.connectors.reward_normalization import NormalizeRewards, UseNormalizedRewards

__all__ = [
    "GAEFromRolloutValues",
    "GAEWithValuePredictions",
    "NormalizeRewards",
    "UseNormalizedRewards",
]
