"""How the analyses write their results: all files or none, JSON, PNG, Markdown tables.

Every analysis computes all its outputs first and then writes them with
:func:`write_files`, so that a failure leaves the files of an earlier run as
they were. Plain Python and numpy: importing this module imports neither
Ray, torch nor matplotlib.
"""

from __future__ import annotations

import io
import json
import os
import uuid
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dve_rllib.analysis.errors import AnalysisError

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def check_out_dir(out: str | os.PathLike) -> None:
    """AnalysisError unless ``out`` is, or can become, a directory.

    Checked before any work and without creating anything, so that an
    analysis that fails later leaves no trace; :func:`prepare_out_dir`
    creates it.
    """
    out = Path(out)
    for path in (out, *out.parents):
        if path.exists():
            if not path.is_dir():
                what = (
                    "is an existing file" if path == out else f"is inside {path}, an existing file"
                )
                raise AnalysisError(f"{out}: output path {what}; give a directory")
            return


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


def write_files(out_dir: str | os.PathLike, files: dict[str, bytes]) -> list[Path]:
    """Write all files or none into ``out_dir`` (created if missing); returns their paths.

    Each file goes to a temp file in out_dir first, then all are moved into
    place with os.replace: a failure while writing leaves every existing
    output as it was (and no temp file behind). os.open with mode 0o666 gives
    the outputs the usual umask permissions (tempfile's would be 0o600).
    """
    out_dir = prepare_out_dir(out_dir)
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


def check_out_file(path: str | os.PathLike | None) -> None:
    """AnalysisError if an output file path is an existing directory (None: no file asked for)."""
    if path is not None and Path(path).is_dir():
        raise AnalysisError(f"{path}: is a directory; give a file path")


def write_file(path: str | os.PathLike, data: bytes) -> Path:
    """Writes one file via a temp file in its directory (:func:`write_files`): never half-written."""
    path = Path(path)
    check_out_file(path)
    [written] = write_files(path.parent, {path.name: data})
    return written


def json_bytes(report: Any) -> bytes:
    """Indented JSON; numpy scalars and arrays become plain numbers and lists."""

    def plain(value: Any) -> Any:
        if isinstance(value, np.ndarray):
            return value.tolist()
        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, os.PathLike):
            return os.fspath(value)
        raise TypeError(f"not JSON serializable: {type(value).__name__}")

    return json.dumps(report, indent=2, default=plain).encode()


def figure_png(figure: Figure, *, tight: bool = True) -> bytes:
    """PNG bytes of a matplotlib figure at 100 dpi (no pyplot: no global state, no display).

    ``tight`` crops the canvas to what is drawn; False keeps the figure's size.
    """
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100, bbox_inches="tight" if tight else None)
    return buffer.getvalue()


def markdown_table(
    header: Sequence[str], rows: Iterable[Sequence[object]], align: str | None = None
) -> str:
    """A Markdown (GFM) table: header, separator and one line per row, no trailing newline.

    ``align`` has one letter per column, ``l`` (default) or ``r`` for
    right-aligned (``---:``). Cells are ``str()``-ed; a ``|`` in one is escaped.
    """
    align = align or "l" * len(header)
    if len(align) != len(header) or set(align) - {"l", "r"}:
        raise ValueError(f"align {align!r}: need one of 'l', 'r' per column ({len(header)})")

    def line(cells: Sequence[object]) -> str:
        if len(cells) != len(header):
            raise ValueError(f"a row of {len(cells)} cells for {len(header)} columns: {cells}")
        return "| " + " | ".join(str(cell).replace("|", r"\|") for cell in cells) + " |"

    separator = "| " + " | ".join("---:" if a == "r" else "---" for a in align) + " |"
    return "\n".join([line(header), separator, *(line(row) for row in rows)])
