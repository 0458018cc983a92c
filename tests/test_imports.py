"""The plain parts import no Ray; registration is one explicit call; layers import downwards."""

import ast
from pathlib import Path

import pytest

from tests.fresh_interpreter import modules_loaded_by, top_level

#: Modules that must stay free of Ray (and so of RLlib and Tune).
RAY_FREE = (
    "dve_rllib",
    "dve_rllib.losses",
    "dve_rllib.models.value_heads",
    "dve_rllib.models.columns",
    "dve_rllib.episode_metrics",
    "dve_rllib.variants",
    "dve_rllib.options",
    "dve_rllib.procgen.env",
    "dve_rllib.testbed.env",
    "dve_rllib.navigation.env",
    "dve_rllib.algorithms.env_probe",  # imports Ray inside its functions only
    "dve_rllib.tuned_examples",
)


@pytest.mark.parametrize("module", RAY_FREE)
def test_module_imports_no_ray(module):
    assert top_level(modules_loaded_by(f"import {module}"), ("ray",)) == []


def test_the_algorithm_package_imports_rllib_and_registers_nothing_until_register():
    # The control: the check above would see RLlib if it were imported. The
    # registry is asserted in the child, so a failure is its traceback.
    code = (
        "import dve_rllib.algorithms\n"
        "from ray.tune.registry import ENV_CREATOR, TRAINABLE_CLASS, _global_registry\n"
        "assert not _global_registry.contains(TRAINABLE_CLASS, 'DVEPPO')\n"
        "assert not _global_registry.contains(ENV_CREATOR, 'procgen')\n"
        "import dve_rllib\n"
        "dve_rllib.register()\n"
        "assert _global_registry.contains(TRAINABLE_CLASS, 'DVEPPO')\n"
        "assert _global_registry.contains(TRAINABLE_CLASS, 'DVEIMPALA')\n"
        "assert _global_registry.contains(ENV_CREATOR, 'procgen')\n"
        "assert _global_registry.contains(ENV_CREATOR, 'dve_testbed')"
    )
    assert "ray.rllib" in modules_loaded_by(code)


def test_package_attributes_load_lazily():
    import dve_rllib

    assert dve_rllib.DVEPPOConfig.__name__ == "DVEPPOConfig"
    assert dve_rllib.DVEPPO.__name__ == "DVEPPO"
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        dve_rllib.nope  # noqa: B018


@pytest.mark.parametrize(
    "module, forbidden",
    [
        (  # training
            "dve_rllib.algorithms",
            ("dve_rllib.analysis", "dve_rllib.cli", "dve_rllib.experiments"),
        ),
        ("dve_rllib.models", ("dve_rllib.algorithms", "dve_rllib.analysis", "dve_rllib.cli")),
        ("dve_rllib.procgen.env", ("dve_rllib.models", "dve_rllib.algorithms")),
        ("dve_rllib.navigation.env", ("dve_rllib.models", "dve_rllib.algorithms")),
        ("dve_rllib.analysis.results", ("dve_rllib.cli",)),
        ("dve_rllib.testbed.study", ("dve_rllib.cli",)),
    ],
)
def test_layers_import_only_downwards(module, forbidden):
    loaded = sorted(m for m in modules_loaded_by(f"import {module}") if m.startswith("dve_rllib"))
    assert not [m for m in loaded if m.startswith(forbidden)], loaded


PACKAGE = Path(__file__).resolve().parents[1] / "dve_rllib"


def _root_names_imported(path: Path) -> list[str]:
    """What ``path`` takes from the package root itself (not from a submodule of it)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found += [alias.name for alias in node.names if alias.name == "dve_rllib"]
        elif isinstance(node, ast.ImportFrom) and node.module == "dve_rllib" and node.level == 0:
            for alias in node.names:
                submodule = PACKAGE / alias.name
                if not (submodule.with_suffix(".py").is_file() or submodule.is_dir()):
                    found.append(f"from dve_rllib import {alias.name}")
    return found


@pytest.mark.parametrize("layer", ["algorithms", "models", "connectors", "envs"])
def test_lower_layers_do_not_import_the_package_root(layer):
    # The root (register(), the lazy DVEPPOConfig) sits above every layer: a layer
    # that imported it, e.g. to register on import, would run an arrow upwards.
    offenders = {
        str(path.relative_to(PACKAGE)): names
        for path in sorted((PACKAGE / layer).rglob("*.py"))
        if (names := _root_names_imported(path))
    }
    assert offenders == {}


def _dve_modules_imported(path: Path) -> set[str]:
    """Every dve_rllib module ``path`` imports, at the top or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names if alias.name.startswith("dve_rllib.")}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("dve_rllib."):
            found.add(node.module)
    return found


@pytest.mark.parametrize(
    "layer, forbidden",
    [
        ("algorithms", ("dve_rllib.analysis", "dve_rllib.cli", "dve_rllib.experiments")),
        ("connectors", ("dve_rllib.analysis", "dve_rllib.cli", "dve_rllib.experiments")),
        ("models", ("dve_rllib.algorithms", "dve_rllib.analysis", "dve_rllib.cli")),
        ("envs", ("dve_rllib.models", "dve_rllib.algorithms", "dve_rllib.analysis")),
        ("experiments", ("dve_rllib.cli",)),
        ("analysis", ("dve_rllib.cli",)),
    ],
)
def test_no_import_runs_upwards_even_inside_a_function(layer, forbidden):
    # A function-level import hides from the fresh-interpreter test above
    # until the function runs; the source shows it.
    offenders = {}
    for path in sorted((PACKAGE / layer).rglob("*.py")):
        upward = sorted(m for m in _dve_modules_imported(path) if m.startswith(forbidden))
        if upward:
            offenders[str(path.relative_to(PACKAGE))] = upward
    assert offenders == {}


#: The method core (docs/architecture.md): the top-level modules and these folders.
CORE_FOLDERS = ("models", "algorithms", "connectors", "checkpoint")
DOMAINS = ("dve_rllib.procgen", "dve_rllib.navigation", "dve_rllib.testbed")


def test_the_core_imports_no_domain_even_inside_a_function():
    # The default module's spec names the domains' modules as import paths
    # (models/spec.py), resolved when a module is built, never imported here.
    core = [p for p in PACKAGE.glob("*.py") if p.name != "__init__.py"]
    core += [p for folder in CORE_FOLDERS for p in sorted((PACKAGE / folder).rglob("*.py"))]
    offenders = {
        str(path.relative_to(PACKAGE)): found
        for path in core
        if (found := sorted(m for m in _dve_modules_imported(path) if m.startswith(DOMAINS)))
    }
    assert offenders == {}


def test_the_default_spec_loads_no_domain_until_it_builds():
    loaded = modules_loaded_by("import dve_rllib.models.spec\nimport dve_rllib.algorithms")
    assert not [m for m in loaded if m.startswith(DOMAINS)], sorted(loaded)
