"""RLlib connector pieces: ppo2's reward normalisation, GAE that keeps V_old, observation padding.

Where each piece runs in the pipelines: docs/ppo2.md and docs/model.md.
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
