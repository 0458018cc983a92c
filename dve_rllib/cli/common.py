"""What the ``rllib`` commands share: exit statuses, error output, parent parsers.

Parent parsers (``argparse`` ``parents=[...]``) keep one definition of each
flag that several commands take. Each is built by a function, because
argparse copies the actions of a parent into every child.
"""

from __future__ import annotations

import argparse
import sys

from dve_rllib.analysis.errors import AnalysisError
from dve_rllib.cli.experiment import ExperimentError

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


class UsageError(Exception):
    """Bad command-line input that no library function reports: exit status 2."""


#: Errors that mean bad input (a path, key or value named in the message): exit status 2.
USAGE_ERRORS: tuple[type[Exception], ...] = (UsageError, AnalysisError, ExperimentError)


def print_error(err: BaseException | str) -> None:
    """One ``rllib: error: ...`` line on stderr."""
    print(f"rllib: error: {err}", file=sys.stderr)


def print_warning(message: Warning | str) -> None:
    """One ``rllib: warning: ...`` line on stderr."""
    print(f"rllib: warning: {message}", file=sys.stderr)


def ray_parent() -> argparse.ArgumentParser:
    """``--ray-address``, ``--ray-num-cpus``, ``--ray-num-gpus``: which Ray to use."""
    parent = argparse.ArgumentParser(add_help=False)
    group = parent.add_argument_group("Ray")
    group.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="join a running Ray cluster (ray.init(address=ADDR), e.g. 'auto' or "
        "127.0.0.1:6379) instead of starting a local one on 127.0.0.1",
    )
    group.add_argument(
        "--ray-num-cpus",
        type=positive_int,
        metavar="N",
        help="CPUs of the local Ray instance (default: all of this machine's)",
    )
    group.add_argument(
        "--ray-num-gpus",
        type=non_negative_int,
        metavar="N",
        help="GPUs of the local Ray instance (default: those Ray detects)",
    )
    return parent


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}")
    return value


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
