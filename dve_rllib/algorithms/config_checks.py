"""Checks shared by the project's algorithm configs (PPO2Config and the DVE configs)."""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from typing import Any

from dve_rllib.options import OLD_MODEL_CONFIG_KEYS, is_number

_OLD_KEY_OF = {new: old for old, new in OLD_MODEL_CONFIG_KEYS.items()}


def is_finite_number(value: Any) -> bool:
    return is_number(value) and math.isfinite(value)


def check_owned_model_keys(config: Any, owned: Mapping[str, Any], setter: str) -> None:
    """Raises ValueError if the user's model_config sets a key that a config option sets.

    ``owned``: the option values the config passes to the RLModule (model_config key =
    option name). The RLModule would see a user's value in place of the option's
    (RLlib merges the user's model_config last), so a different value, or the key's
    old name, is refused with the option to use instead.
    """
    model_config = config.model_config
    for key, value in owned.items():
        old = _OLD_KEY_OF.get(key)
        for name in (old, key) if old else (key,):
            if name in model_config and (name != key or model_config[name] != value):
                raise ValueError(
                    f"model_config[{name!r}] is set by the option {key}; use "
                    f"{setter}({key}=...) or the config key {key!r} instead"
                )


def renamed_arguments(old: Mapping[str, Any], renames: Mapping[str, str], setter: str) -> dict:
    """The new names of deprecated setter arguments, each with a one-line DeprecationWarning.

    Raises TypeError on an argument that is neither (as Python would).
    """
    new = {}
    for name, value in old.items():
        if name not in renames:
            raise TypeError(f"{setter}() got an unexpected keyword argument {name!r}")
        warnings.warn(
            f"{setter}({name}=...) is deprecated; use {setter}({renames[name]}=...)",
            DeprecationWarning,
            stacklevel=3,
        )
        new[renames[name]] = value
    return new
