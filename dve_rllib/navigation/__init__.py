"""Visual navigation as in SAVN (Wortsman et al., CVPR 2019): the task, its data, the env.

- ``lattice``: agent states, SAVN's stepping rule, scenes as graphs, BFS.
- ``task``: scenes, splits, targets, rewards and episode lengths.
- ``savn_format``: SAVN's offline data and episode files, read and written;
  ``savn_codec``: its pickles, loaded safely without SAVN or torch;
  ``savn_backend``: the "savn_offline" backend over that data.
- ``miniworld_scenes`` (layouts), ``miniworld_world`` (MiniWorld, headless),
  ``miniworld_lattice`` (free points, moves, visibility), ``miniworld_backend``
  (the "miniworld" backend), ``miniworld_export`` (its scenes in SAVN's format).
- ``ai2thor_backend``: the live AI2-THOR simulator (the "ai2thor" backend).
- ``env``: ``NavigationEnv`` over any backend (registered with Ray as "navigation").
- ``metrics``: success, SPL and SAVN's buckets.

Importing this package imports neither Ray nor h5py, networkx or MiniWorld.
"""

from dve_rllib.navigation.env import NavigationEnv, make_backend, make_navigation_env

__all__ = ["NavigationEnv", "make_backend", "make_navigation_env"]
