"""The algorithms: PPO2Config (the paper's ppo2 baseline), DVEPPO and DVEIMPALA, the L_CC schedule.

Files, by what they hold:

- ``ppo2.py``, ``ppo2_learner.py``, ``minibatches.py``: ppo2's PPO (config,
  learner, minibatches), usable without DVE.
- ``dve_config.py``, ``dve_algorithm.py``: the DVE options (``.dve(...)``) and
  the algorithm side of L_CC (the schedule, its state and results), for any
  RLlib algorithm.
- ``cc_schedule.py``: when L_CC is on (plain Python); ``cc_loss.py``: the
  learner side of L_CC; ``phase_timers.py``: the learner's phase timers.
- ``dve_ppo.py``, ``dve_impala.py``, ``dve_learners.py``: DVEPPO and
  DVEIMPALA, their configs and learners.
- ``savn.py``: SAVN (Wortsman et al. 2019) on DVEIMPALA: its module adapts the
  policy inside every episode (``dve_rllib.models.savn_module``).

Importing registers nothing: call :func:`dve_rllib.register` to name
``"DVEPPO"``, ``"DVEIMPALA"``, ``"SAVN"`` or the project's envs in Tune or in
``.environment(...)``.
"""

from dve_rllib.algorithms.cc_schedule import SCHEDULES, CCSchedule, PlateauRule
from dve_rllib.algorithms.dve_impala import DVEIMPALA, DVEIMPALAConfig
from dve_rllib.algorithms.dve_ppo import DVEPPO, DVEPPOConfig
from dve_rllib.algorithms.ppo2 import PPO2Config
from dve_rllib.algorithms.savn import SAVN, SAVNConfig

__all__ = [
    "DVEIMPALA",
    "DVEIMPALAConfig",
    "DVEPPO",
    "DVEPPOConfig",
    "PPO2Config",
    "SAVN",
    "SAVNConfig",
    "CCSchedule",
    "PlateauRule",
    "SCHEDULES",
]
