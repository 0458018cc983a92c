"""``rllib ARGS`` in this process, for the CLI tests where a subprocess adds nothing."""

from __future__ import annotations

import pytest

from dve_rllib.cli.main import main


def rllib(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """Runs ``rllib ARGS`` in this process: (exit status, stdout, stderr)."""
    try:
        status = main(list(args))
    except SystemExit as done:  # argparse's usage errors and --help
        status = done.code
    out, err = capsys.readouterr()
    return status, out, err
