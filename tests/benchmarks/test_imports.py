"""The benchmark scripts import each other without a circle (read from their import statements)."""

from __future__ import annotations

import ast
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


def _imports(path: Path) -> set[str]:
    """The benchmarks/ modules ``path`` imports, anywhere in the file."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
        elif isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
    return {n.split(".")[1] for n in names if n.startswith("benchmarks.") and n.count(".") == 1}


def test_no_import_circle_between_benchmark_files():
    graph = {path.stem: _imports(path) for path in BENCHMARKS.glob("*.py")}
    assert graph["throughput"] >= {"roofline", "common", "reporting"}
    done: set[str] = set()

    def visit(name: str, stack: tuple[str, ...]) -> None:
        assert name not in stack, " -> ".join((*stack, name))
        if name in done:
            return
        for imported in graph.get(name, ()):
            visit(imported, (*stack, name))
        done.add(name)

    for name in graph:
        visit(name, ())
