"""The DVE configs' default RLModuleSpec: its build picks the domain's module for the env.

With ``module_class`` the base :class:`~dve_rllib.models.actor_critic.ActorCriticRLModule`,
:meth:`ActorCriticRLModuleSpec.build` builds the class that ``model_config["encoder"]``
and the observation space name (NavigationEnv's Dict -> the navigation module,
else the ProcGen module). The table holds import paths, resolved when the
module is built: the core imports no domain. Checkpoints record the built class.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any

import gymnasium as gym
from ray.rllib.core.rl_module.rl_module import RLModule, RLModuleSpec

from dve_rllib.models.actor_critic import ActorCriticRLModule

#: Each network's module, as "module.path:ClassName".
MODULE_CLASSES = {
    "procgen": "dve_rllib.procgen.module:ProcGenRLModule",
    "navigation": "dve_rllib.navigation.module:NavigationRLModule",
}

#: The keys of NavigationEnv's observation that ``encoder="auto"`` looks for.
NAVIGATION_KEYS = ("visual", "target", "previous_action")


def module_class_for(model_config: Any, observation_space: gym.Space | None) -> type:
    """The ActorCriticRLModule subclass for ``model_config["encoder"]`` and the space.

    ``"navigation"``, or ``"auto"`` on a Dict with NavigationEnv's keys: the
    navigation module; anything else the ProcGen module (which refuses a bad
    ``encoder`` or a Dict space with a one-line error).
    """
    if dataclasses.is_dataclass(model_config):
        model_config = dataclasses.asdict(model_config)
    encoder = (model_config or {}).get("encoder", "auto")
    navigation = isinstance(observation_space, gym.spaces.Dict) and all(
        key in observation_space.spaces for key in NAVIGATION_KEYS
    )
    name = (
        "navigation" if encoder == "navigation" or (encoder == "auto" and navigation) else "procgen"
    )
    module_path, class_name = MODULE_CLASSES[name].split(":")
    return getattr(importlib.import_module(module_path), class_name)


@dataclasses.dataclass
class ActorCriticRLModuleSpec(RLModuleSpec):
    """RLModuleSpec whose ``module_class`` ActorCriticRLModule (the default) builds a subclass."""

    module_class: type[RLModule] | None = ActorCriticRLModule

    def build(self) -> RLModule:
        if self.module_class is not ActorCriticRLModule:
            return super().build()
        concrete = module_class_for(self.model_config, self.observation_space)
        return RLModuleSpec.build(dataclasses.replace(self, module_class=concrete))
