"""DVEPPO: the algorithm, its config, its learner and the L_CC schedule."""

from dve_rllib.algorithms.cc_schedule import SCHEDULES, CCSchedule, PlateauRule
from dve_rllib.algorithms.dve_ppo import DVEPPO, DVEPPOConfig

__all__ = ["DVEPPO", "DVEPPOConfig", "CCSchedule", "PlateauRule", "SCHEDULES"]
