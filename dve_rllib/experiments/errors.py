"""The error of the experiment machinery, and the words its messages are made of."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from dve_rllib.options import suggestion


class ExperimentError(ValueError):
    """An experiment that cannot run as given: its file, an override, a value or a resource.

    The message is complete and meant for the user as is: it names where the
    problem is and what is allowed.
    """


def suggest(key: Any, valid: Mapping[str, Any], renamed: Mapping[str, str] | None = None) -> str:
    """ " (renamed to 'new')" or "; did you mean 'a' or 'b'?" for an unknown `key`, or ''."""
    if isinstance(key, str) and renamed and key in renamed:
        return f" (renamed to {renamed[key]!r})"
    return suggestion(key, valid)


def first_line(err: BaseException) -> str:
    """The first line of an error's message (its type's name if it has none)."""
    text = str(err).strip() or type(err).__name__
    return text.splitlines()[0]
