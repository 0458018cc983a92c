"""The error of the experiment machinery, and the words its messages are made of."""

from __future__ import annotations

import difflib
from collections.abc import Mapping
from typing import Any


class ExperimentError(ValueError):
    """An experiment that cannot run as given: its file, an override, a value or a resource.

    The message is complete and meant for the user as is: it names where the
    problem is and what is allowed.
    """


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


def suggest(key: Any, valid: Mapping[str, Any], renamed: Mapping[str, str] | None = None) -> str:
    """ " (renamed to 'new')" or "; did you mean 'a' or 'b'?" for an unknown `key`, or ''."""
    if not isinstance(key, str):
        return ""
    if renamed and key in renamed:
        return f" (renamed to {renamed[key]!r})"
    close = difflib.get_close_matches(key, list(valid), n=2, cutoff=0.6)
    return f"; did you mean {' or '.join(map(repr, close))}?" if close else ""


def first_line(err: BaseException) -> str:
    """The first line of an error's message (its type's name if it has none)."""
    text = str(err).strip() or type(err).__name__
    return text.splitlines()[0]
