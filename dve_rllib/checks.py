"""Checks shared by the config resolvers of the envs, the backends, the model, the CLI and the analyses.

``resolve_options`` is the opening every config resolver shares (unknown
keys refused, dropped or kept; the defaults merged in); ``is_int`` and
``is_number`` are the type checks of the values that follow. What a value
may be is each resolver's own business, and so are its error messages.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np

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
    renamed: Mapping[str, str] | None = None,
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
        renamed: Old names of options, ``{old: new}``: a value set under an
            old name moves to the new one (one set under the new name wins),
            before unknown keys are looked for.

    Returns:
        A new dict: every key of ``defaults`` (plus, with "keep", the unknown ones).
    """
    if unknown not in UNKNOWN_KEYS:
        raise ValueError(f"unknown={unknown!r}: allowed are {', '.join(UNKNOWN_KEYS)}")
    if dataclasses.is_dataclass(given) and not isinstance(given, type):
        given = dataclasses.asdict(given)
    given = dict(given or {})
    for old, new in (renamed or {}).items():
        if old in given:
            value = given.pop(old)
            given.setdefault(new, value)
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
