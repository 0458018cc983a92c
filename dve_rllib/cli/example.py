"""``rllib example list|get|run|generate``: the tuned experiment files shipped with dve_rllib."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dve_rllib.cli import train
from dve_rllib.cli.common import EXIT_FAILED, EXIT_OK, UsageError
from dve_rllib.experiments.files import load_yaml
from dve_rllib.tuned_examples import example_names, example_path

# The generator is imported by its command only: it loads gymnasium, which --help does not need.

DESCRIPTION = """\
``rllib example list|get|run|generate``: the tuned experiment files shipped with dve_rllib.

``list`` names them with the title of each (its first comment line),
``get NAME`` prints one (or writes it with ``--out``, to edit and run with
``rllib train file``), ``run NAME`` trains it as ``rllib train file`` would,
taking the same options. ``generate`` rewrites them from their one table of
settings (``dve_rllib/tuned_examples/generate.py``), for maintainers;
``generate --check`` only reports stale files (exit 1).
"""


def add_parser(commands: argparse._SubParsersAction) -> None:
    example = commands.add_parser(
        "example",
        help="list, print, run or regenerate the tuned examples: rllib example list|get|run",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    actions = example.add_subparsers(dest="action", metavar="ACTION", required=True)
    listing = actions.add_parser("list", help="the examples and their titles")
    listing.set_defaults(func=list_examples)
    get = actions.add_parser(
        "get",
        help="print an example's YAML (or write it with --out)",
        description="Print the YAML of a tuned example, or write it to a file to edit.",
    )
    get.add_argument("name", metavar="NAME", help="an example name, e.g. coinrun_short")
    get.add_argument("--out", type=Path, metavar="FILE", help="write it to FILE instead")
    get.add_argument("--force", action="store_true", help="overwrite FILE if it exists")
    get.set_defaults(func=get_example)
    run = actions.add_parser(
        "run",
        help="train an example (the options of rllib train file)",
        description="Train a tuned example: rllib train file on the packaged file.",
        parents=[train.options_parent()],
    )
    run.add_argument("name", metavar="NAME", help="an example name, e.g. coinrun_short")
    run.set_defaults(func=run_example)
    generate = actions.add_parser(
        "generate",
        help="rewrite the example files from their table of settings (maintainers)",
        description="Rewrite the tuned example YAMLs from dve_rllib/tuned_examples/generate.py.",
    )
    generate.add_argument(
        "--check", action="store_true", help="only check that the files are current (exit 1 if not)"
    )
    generate.set_defaults(func=generate_examples)


def example_title(path: Path) -> str:
    """The first comment line of an example file, without its '#'."""
    with path.open(encoding="utf-8") as stream:
        for line in stream:
            if line.startswith("#"):
                return line.lstrip("#").strip()
            if line.strip():
                break
    return ""


def list_examples(args: argparse.Namespace) -> int:
    names = example_names()
    width = max(map(len, names))
    for name in names:
        print(f"{name:<{width}}  {example_title(example_path(name))}")
    return EXIT_OK


def get_example(args: argparse.Namespace) -> int:
    text = _example_path(args.name).read_text(encoding="utf-8")
    if args.out is None:
        sys.stdout.write(text)
        return EXIT_OK
    if args.out.is_dir():
        raise UsageError(f"--out {args.out}: is a directory; name the file to write")
    if args.out.exists() and not args.force:
        raise UsageError(f"--out {args.out}: exists; add --force to overwrite it")
    try:
        args.out.write_text(text, encoding="utf-8")
    except OSError as err:
        raise UsageError(f"--out {args.out}: cannot write: {err.strerror}") from None
    print(f"wrote {args.out}; run it with: rllib train file {args.out}", file=sys.stderr)
    return EXIT_OK


def run_example(args: argparse.Namespace) -> int:
    path = _example_path(args.name)
    return train.train_experiments(load_yaml(path), str(path), args)


def generate_examples(args: argparse.Namespace) -> int:
    from dve_rllib.tuned_examples import generate

    if args.check:
        stale = generate.stale_files()
        if stale:
            print(
                f"stale tuned examples (run rllib example generate): {', '.join(stale)}",
                file=sys.stderr,
            )
            return EXIT_FAILED
        return EXIT_OK
    changed = generate.write_files()
    print(f"wrote {len(generate.all_files())} examples ({len(changed)} changed)", file=sys.stderr)
    return EXIT_OK


def _example_path(name: str) -> Path:
    try:
        return example_path(name)
    except KeyError as err:
        raise UsageError(err.args[0]) from None
