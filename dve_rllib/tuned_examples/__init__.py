"""The tuned examples: experiment YAMLs shipped with the package.

``rllib example list`` / ``rllib example get NAME`` read them from here (package
data, so a wheel install has them too); ``generate.py`` writes them.
"""

from __future__ import annotations

import difflib
from pathlib import Path

EXAMPLES_DIR = Path(__file__).resolve().parent


def example_names() -> list[str]:
    """The names of the shipped examples (file names without ``.yaml``), sorted."""
    return sorted(path.stem for path in EXAMPLES_DIR.glob("*.yaml"))


def example_path(name: str) -> Path:
    """The file of example ``name`` (with or without ``.yaml``); KeyError naming the choices."""
    stem = name.removesuffix(".yaml")
    path = EXAMPLES_DIR / f"{stem}.yaml"
    if not path.is_file():
        close = difflib.get_close_matches(stem, example_names(), n=3, cutoff=0.5)
        hint = f"; did you mean {' or '.join(close)}?" if close else ""
        raise KeyError(f"no tuned example named {name!r}{hint} (rllib example list shows all)")
    return path
