"""Encoders, the DVE value head, the actor-critic RLModule base and its default spec."""

from dve_rllib.models.encoders import ImpalaCNN, MLPEncoder
from dve_rllib.models.value_heads import DVEValueHead

__all__ = ["ImpalaCNN", "MLPEncoder", "DVEValueHead", "ActorCriticRLModule"]


def __getattr__(name: str):
    # The RLModule imports RLlib (heavy); the plain-torch parts above do not need it.
    if name == "ActorCriticRLModule":
        from dve_rllib.models.actor_critic import ActorCriticRLModule

        return ActorCriticRLModule
    raise AttributeError(name)
