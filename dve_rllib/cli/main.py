"""Entry point of the ``rllib`` console script."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import NoReturn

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


class RllibArgumentParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line, like every other bad input of ``rllib``.

    argparse prints the whole usage text before its error; here the line
    names the command, the problem and where its help is. Subcommand
    parsers get this class too (``add_subparsers`` uses the parent's class).
    """

    def error(self, message: str) -> NoReturn:
        command = self.prog.removeprefix("rllib").strip()
        where = f"{command}: " if command else ""
        print_error(f"{where}{message} (see '{self.prog} --help')")
        sys.exit(EXIT_USAGE)


def build_parser() -> argparse.ArgumentParser:
    """The whole ``rllib`` parser (imports no Ray)."""
    parser = RllibArgumentParser(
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
