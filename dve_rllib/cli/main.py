"""Entry point of the ``rllib`` console script."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from dve_rllib.cli.common import EXIT_USAGE, USAGE_ERRORS, print_error

#: The command groups, in the order ``rllib --help`` lists them: (name, module).
#: Each module has ``add_parser(commands)``, which adds its subparser and sets
#: ``func`` (the handler, called with the parsed arguments, returning the exit status).
COMMANDS: tuple[tuple[str, str], ...] = (
    ("train", "dve_rllib.cli.train"),
    ("example", "dve_rllib.cli.example"),
    ("evaluate", "dve_rllib.cli.evaluate"),
    ("results", "dve_rllib.cli.results"),
    ("analyze", "dve_rllib.cli.analyze"),
    ("navigation", "dve_rllib.cli.navigation"),
)


def build_parser() -> argparse.ArgumentParser:
    """The whole ``rllib`` parser (imports no Ray)."""
    parser = argparse.ArgumentParser(
        prog="rllib",
        description="Train, evaluate and analyse RLlib agents from classic experiment "
        "YAML files (the CLI that Ray 2.60 removed, restored by dve_rllib).",
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for _, module in COMMANDS:
        importlib.import_module(module).add_parser(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Runs one command; returns its exit status (2 for bad input, named in one line)."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except USAGE_ERRORS as err:
        print_error(err)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
