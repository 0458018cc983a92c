"""Every option's choices and defaults, and ``resolve_options``, which applies them.

Each option has one name: the setter argument, the config attribute, the YAML key
and, where the RLModule reads it, the model_config key. docs/options.md lists them
with their paper symbols. Plain Python and numpy: no Ray, no torch.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np

#: ``dve_value_head``: the DVE critic (N_b hypotheses + attention) or the baseline's scalar one.
VALUE_HEADS = ("scalar", "dve")
#: ``dve_mu_input``: what the value hypotheses mu_i read, the LSTM output or the CNN features.
MU_INPUTS = ("lstm", "cnn")
#: ``dve_cc_schedule``: when L_CC switches on (``dve_rllib.algorithms.cc_schedule``).
SCHEDULES = ("off", "always", "after", "plateau")
#: ``value_clipping``: ppo2's clipping of the value change, RLlib's clamp of the squared
#: error, or the plain squared error (``dve_rllib.ppo_losses``).
VALUE_CLIPPING = ("ppo2", "rllib", "none")
#: ``advantage_normalization``: per minibatch (ppo2) or per train batch (RLlib).
ADVANTAGE_NORMALIZATION = ("minibatch", "batch")

#: The DVE options (``.dve(...)``) and their defaults: the paper's DVE critic
#: (N_b 3, sec. 6) with L_CC off; k1, k2 are the paper's weights.
DVE_DEFAULTS: dict[str, Any] = {
    "dve_value_head": "dve",
    "dve_num_heads": 3,
    "dve_mu_input": "lstm",
    "dve_k1": 0.1,
    "dve_k2": 1.0,
    "dve_cc_schedule": "off",
    "dve_cc_after_env_steps": 0,
    "dve_plateau_window_env_steps": 5_000_000,
    "dve_plateau_min_growth": 0.05,
    "dve_plateau_patience": 3,
    "dve_plateau_min_env_steps": 0,
}

#: The ppo2 options (``PPO2Config.training(...)``): OpenAI baselines' ppo2, the
#: paper's baseline, where RLlib's PPO differs; reward normalisation is opt-in.
PPO2_DEFAULTS: dict[str, Any] = {
    "value_clipping": "ppo2",
    "advantage_normalization": "minibatch",
    "adam_epsilon": 1e-5,
    "reward_normalization": False,
    "reward_clip": 10.0,
    # Speed, not semantics: the advantages equal RLlib's either way (tested).
    "values_from_rollout": True,
}

#: The SAVN options (``SAVNConfig.savn(...)``) and their defaults, SAVN's own
#: (allenai/savn: ``inner_lr``, ``num_steps`` for SAVN, ``gradient_limit``): one SGD step
#: of the policy on the learned loss after every window of 6 steps, at most 4 per
#: episode, learning rate 1e-4. The RLModule reads them under the same keys.
SAVN_DEFAULTS: dict[str, Any] = {
    "savn_inner_lr": 1e-4,
    "savn_window_steps": 6,
    "savn_max_inner_steps": 4,
}

#: The RLModule's defaults for the option keys it reads, when no config sets them
#: (a bare module, or RLlib's own PPOConfig with this module): the scalar critic of
#: the CNN-LSTM baseline, and no values computed while sampling, since only
#: PPO2's GAE piece reads them. The configs always set all four.
MODULE_DEFAULTS: dict[str, Any] = {
    "dve_value_head": "scalar",
    "dve_num_heads": DVE_DEFAULTS["dve_num_heads"],
    "dve_mu_input": DVE_DEFAULTS["dve_mu_input"],
    "values_from_rollout": False,
}

#: What ``resolve_options`` does with a key that has no default.
UNKNOWN_KEYS = ("raise", "drop", "keep")


def is_int(value: Any) -> bool:
    """An integer (Python or numpy), not a bool: YAML/JSON ``true`` must not pass as 1."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def is_number(value: Any) -> bool:
    """An int or float (Python or numpy), not a bool."""
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(
        value, bool | np.bool_
    )


def describe(value: Any) -> str:
    """'a string', 'a list', ...: the YAML/JSON kind of a value, for messages."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, dict):
        return "a mapping"
    return f"a {type(value).__name__}"


def suggestion(key: Any, names: Iterable[str]) -> str:
    """``"; did you mean 'x'?"`` naming the closest spellings of ``key`` in ``names``, or ``""``."""
    close = (
        difflib.get_close_matches(key, list(names), n=2, cutoff=0.6) if isinstance(key, str) else []
    )
    return f"; did you mean {' or '.join(map(repr, close))}?" if close else ""


def resolve_options(
    given: Mapping[str, Any] | Any | None,
    defaults: Mapping[str, Any],
    *,
    unknown: str = "raise",
    message: Callable[[list[Any]], str] | None = None,
) -> dict[str, Any]:
    """``defaults`` updated with ``given``, after the keys that have no default are handled.

    Args:
        given: The options as set: a mapping, a dataclass instance (RLlib's
            ``DefaultModelConfig``) or None (none set).
        defaults: Every known option with its default, in the order that
            error messages list them.
        unknown: What a key without a default does: "raise" a ValueError;
            "drop" it (a backend is handed the NavigationEnv's whole config,
            whose other keys are not its business); "keep" it (the keys that
            RLlib's ``DefaultModelConfig`` adds and the module ignores).
        message: For "raise": the error's text, given the sorted unknown
            keys; a "did you mean" hint for the first of them is appended.
            The default, ``"config keys [...]: allowed are ..."``, is the
            backends' message.

    Returns:
        A new dict: every key of ``defaults`` (plus, with "keep", the unknown ones).
    """
    if unknown not in UNKNOWN_KEYS:
        raise ValueError(f"unknown={unknown!r}: allowed are {', '.join(UNKNOWN_KEYS)}")
    if dataclasses.is_dataclass(given) and not isinstance(given, type):
        given = dataclasses.asdict(given)
    given = dict(given or {})
    extra = sorted(set(given) - set(defaults))
    if extra and unknown == "raise":
        text = (
            message(extra)
            if message is not None
            else f"config keys {extra}: allowed are {', '.join(map(str, defaults))}"
        )
        raise ValueError(text + suggestion(extra[0], defaults))
    if unknown == "drop":
        given = {key: value for key, value in given.items() if key in defaults}
    return {**defaults, **given}
