"""Dynamic Value Estimation (DVE) on Ray RLlib.

Importing the package registers, with Ray Tune's registry, the env
``"procgen"`` and the algorithm ``"DVEPPO"``, so that experiment YAMLs and
Tune can name them (``env: procgen``, ``run: DVEPPO``).
"""

from dve_rllib.algorithms import DVEPPO, DVEPPOConfig

__all__ = ["DVEPPO", "DVEPPOConfig", "register"]
__version__ = "0.1.0"


def register() -> None:
    """Registers the envs and algorithms with Ray Tune's registry (idempotent)."""
    from ray.tune.registry import register_trainable

    from dve_rllib.envs import register_envs

    register_envs()
    register_trainable("DVEPPO", DVEPPO)


register()
