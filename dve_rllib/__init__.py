"""Dynamic Value Estimation (DVE) on Ray RLlib.

:func:`register` names the algorithms and envs in Tune's registry; the algorithm
classes and configs load on first use (``from dve_rllib import DVEPPOConfig``).
Importing the package imports neither Ray nor RLlib.
"""

from __future__ import annotations

from typing import Any

# Ray, RLlib and the domains are imported inside the functions below, so that
# importing the package stays Ray-free; rllib_private itself imports no Ray.
from dve_rllib import rllib_private

__all__ = [
    "DVEIMPALA",
    "DVEIMPALAConfig",
    "DVEPPO",
    "DVEPPOConfig",
    "PPO2Config",
    "SAVN",
    "SAVNConfig",
    "register",
    "register_envs",
]
__version__ = "0.1.0"


def register() -> None:
    """Registers the envs and algorithms with Ray Tune's registry, for this driver process.

    Names: envs ``"procgen"``, ``"dve_testbed"`` and ``"navigation"``, algorithms
    ``"DVEPPO"``, ``"DVEIMPALA"`` and ``"SAVN"``. Call it once in the driver before
    Tune or RLlib resolve those names (idempotent). Tune keeps its registry per Ray
    job, so the names are registered again after every later ``ray.init``.
    """
    _register_names()
    rllib_private.run_after_each_ray_init(_register_names_for_this_job)


def _register_names() -> None:
    from ray.tune.registry import register_trainable

    from dve_rllib.algorithms.dve_impala import DVEIMPALA
    from dve_rllib.algorithms.dve_ppo import DVEPPO
    from dve_rllib.navigation.savn.algorithm import SAVN

    register_envs()
    register_trainable("DVEPPO", DVEPPO)
    register_trainable("DVEIMPALA", DVEIMPALA)
    register_trainable("SAVN", SAVN)


def register_envs() -> None:
    """Registers the env creators with Tune's registry: "procgen", "dve_testbed", "navigation".

    The "procgen" creator returns a ``ProcgenVectorEnv`` when the config has
    ``num_envs`` (RLlib's ``gym_env_vectorize_mode="vector_entry_point"``)
    and a ``ProcgenEnv`` otherwise.
    """
    from ray.tune.registry import register_env

    from dve_rllib.navigation.env import make_navigation_env
    from dve_rllib.procgen.env import make_procgen
    from dve_rllib.testbed.env import MultiSceneTestbed

    register_env("procgen", make_procgen)
    register_env("dve_testbed", MultiSceneTestbed)
    register_env("navigation", make_navigation_env)


def _register_names_for_this_job() -> None:
    rllib_private.key_tune_registry_by_this_job()
    _register_names()


def __getattr__(name: str) -> Any:
    if name in ("SAVN", "SAVNConfig"):
        from dve_rllib.navigation.savn import algorithm

        return getattr(algorithm, name)
    if name in __all__ and name not in ("register", "register_envs"):
        from dve_rllib import algorithms

        return getattr(algorithms, name)
    raise AttributeError(f"module 'dve_rllib' has no attribute {name!r}")
