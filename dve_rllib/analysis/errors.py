"""The error every analysis raises for bad input, and the checks that raise it."""

from __future__ import annotations


class AnalysisError(Exception):
    """Bad input to an analysis: the message names the argument, path or key and the problem.

    The ``rllib`` commands turn it into one ``rllib: error:`` line and exit status 2.
    """


def require_positive(**values: int) -> None:
    """AnalysisError naming the first of these integer arguments that is below 1."""
    for name, value in values.items():
        if value < 1:
            raise AnalysisError(f"{name} must be >= 1, got {value}")
