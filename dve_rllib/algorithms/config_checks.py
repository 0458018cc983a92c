"""Checks shared by the project's algorithm configs (PPO2Config and the DVE configs)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from dve_rllib.options import is_number


def is_finite_number(value: Any) -> bool:
    return is_number(value) and math.isfinite(value)


def check_owned_model_keys(config: Any, owned: Mapping[str, Any], setter: str) -> None:
    """Raises ValueError if the user's model_config sets a key that a config option sets.

    ``owned``: the option values the config passes to the RLModule (model_config key =
    option name). The RLModule would see a user's value in place of the option's
    (RLlib merges the user's model_config last), so a different value is refused
    with the option to use instead.
    """
    model_config = config.model_config
    for key, value in owned.items():
        if key in model_config and model_config[key] != value:
            raise ValueError(
                f"model_config[{key!r}] is set by the option {key}; use "
                f"{setter}({key}=...) or the config key {key!r} instead"
            )
