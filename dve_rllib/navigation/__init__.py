"""Visual navigation as in SAVN (Wortsman et al., CVPR 2019): the task, its scene backends, the env.

``config`` (the env_config check), ``env`` (``NavigationEnv``, Ray's
"navigation"), ``task``, ``lattice``, ``metrics``, ``callbacks``,
``backends/`` (offline, miniworld, ai2thor), ``savn/``, ``module`` and
``evaluate``. Importing this package imports neither Ray nor h5py, networkx
or MiniWorld.
"""

from dve_rllib.navigation.env import NavigationEnv, make_backend, make_navigation_env

__all__ = ["NavigationEnv", "make_backend", "make_navigation_env"]
