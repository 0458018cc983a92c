"""The algorithms: PPO2Config (the paper's ppo2 baseline), DVEPPO and DVEIMPALA, the L_CC schedule.

Importing the package imports no RLlib: the names below load on first use.
Importing registers nothing: call :func:`dve_rllib.register` to name
``"DVEPPO"`` or ``"DVEIMPALA"`` in Tune or in ``.environment(...)``.
"""

import importlib
from typing import Any

#: Each public name and the module that defines it.
_WHERE = {
    "CCSchedule": "cc_schedule",
    "PlateauRule": "cc_schedule",
    "SCHEDULES": "cc_schedule",
    "DVEIMPALA": "dve_impala",
    "DVEIMPALAConfig": "dve_impala",
    "DVEPPO": "dve_ppo",
    "DVEPPOConfig": "dve_ppo",
    "PPO2Config": "ppo2",
}
__all__ = list(_WHERE)


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
