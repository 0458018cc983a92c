"""What a piece of code imports, run in a fresh interpreter (this one has Ray loaded already)."""

from __future__ import annotations

import json
import subprocess
import sys


def modules_loaded_by(code: str, cwd: str | None = None) -> set[str]:
    """The names in ``sys.modules`` after running ``code`` in a new Python process."""
    script = f"{code}\nimport json as _json, sys as _sys\nprint(_json.dumps(sorted(_sys.modules)))"
    completed = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=cwd
    )
    assert completed.returncode == 0, completed.stderr
    return set(json.loads(completed.stdout.strip().splitlines()[-1]))


def top_level(modules: set[str], names: tuple[str, ...]) -> list[str]:
    """The ``names`` (top-level packages) that ``modules`` contains, or a submodule of."""
    return sorted({m.split(".")[0] for m in modules} & set(names))
