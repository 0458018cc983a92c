"""The paper's evaluation and analyses: results tables, the testbed study, value clusters.

The command modules listed in ``dve_rllib.cli.rllib.ANALYSIS_COMMANDS``
expose ``register_cli(subcommands)``, which adds their ``rllib`` subcommands
(``value_clusters`` adds the ``analyze`` group, ``decomposition`` joins it); the commands raise :class:`AnalysisError` for bad input
(a missing path, an empty run directory, a checkpoint of the wrong kind),
which the CLI turns into one message and exit status 2.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path

from dve_rllib.analysis.errors import AnalysisError

__all__ = ["AnalysisError", "prepare_out_dir", "write_files"]


def prepare_out_dir(out_dir: str | os.PathLike) -> Path:
    """The output directory, created if missing; AnalysisError if it is a file or cannot be made."""
    path = Path(out_dir)
    if path.exists() and not path.is_dir():
        raise AnalysisError(f"{path}: output path exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise AnalysisError(f"{path}: cannot create the output directory: {err}") from err
    return path


def write_files(out_dir: Path, files: dict[str, bytes]) -> list[Path]:
    """Write all files or none: each to a temp file in out_dir, then os.replace them all.

    A failure while writing leaves every existing output as it was (and no
    temp file behind). os.open with mode 0o666 gives the outputs the usual
    umask permissions (tempfile's would be 0o600).
    """
    pending: list[tuple[Path, Path]] = []
    try:
        for name, data in files.items():
            temp = out_dir / f".{name}.{uuid.uuid4().hex[:12]}.tmp"
            fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            pending.append((temp, out_dir / name))
            with os.fdopen(fd, "wb") as handle:
                handle.write(data)
        for temp, target in pending:
            os.replace(temp, target)
    except OSError as err:
        raise AnalysisError(f"{out_dir}: cannot write the outputs: {err}") from err
    finally:
        for temp, _ in pending:
            temp.unlink(missing_ok=True)
    return [target for _, target in pending]
