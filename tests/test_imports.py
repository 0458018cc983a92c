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


def _dve_modules_imported(path: Path) -> set[str]:
    """Every dve_rllib module ``path`` imports, at the top or inside a function.

    ``from dve_rllib import x`` counts as ``dve_rllib.x`` when x is a submodule and
    as ``dve_rllib`` (the package root) otherwise.
    """
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names if alias.name.startswith("dve_rllib")}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            if node.module == "dve_rllib":
                for alias in node.names:
                    submodule = PACKAGE / alias.name
                    is_module = submodule.with_suffix(".py").is_file() or submodule.is_dir()
                    found.add(f"dve_rllib.{alias.name}" if is_module else "dve_rllib")
            elif (node.module or "").startswith("dve_rllib."):
                found.add(node.module)
    return found


#: The three layers of docs/architecture.md.
CORE_FOLDERS = ("models", "algorithms", "connectors", "checkpoint")
DOMAINS = ("dve_rllib.procgen", "dve_rllib.navigation", "dve_rllib.testbed")
TOOLING = (
    "dve_rllib.experiments",
    "dve_rllib.analysis",
    "dve_rllib.cli",
    "dve_rllib.local_ray",
    "dve_rllib.tuned_examples",
)
#: The tooling a domain may use: leaves that import no domain (checked below).
TOOLING_FOR_DOMAINS = (
    "dve_rllib.analysis.errors",
    "dve_rllib.analysis.outputs",
    "dve_rllib.local_ray.head",
)


def _core_files() -> list[Path]:
    core = [p for p in sorted(PACKAGE.glob("*.py")) if p.name != "__init__.py"]
    return core + [p for folder in CORE_FOLDERS for p in sorted((PACKAGE / folder).rglob("*.py"))]


def _offenders(paths, bad) -> dict[str, list[str]]:
    return {
        str(path.relative_to(PACKAGE)): found
        for path in paths
        if (found := sorted(m for m in _dve_modules_imported(path) if bad(m)))
    }


def test_the_core_imports_no_domain_no_tooling_and_not_the_root_even_inside_a_function():
    # The default module's spec names the domains' modules as import paths
    # (models/spec.py), resolved when a module is built, never imported here.
    # A function-level import hides from the fresh-interpreter tests above
    # until the function runs; the source shows it.
    def bad(module: str) -> bool:
        return module == "dve_rllib" or module.startswith(DOMAINS + TOOLING)

    assert _offenders(_core_files(), bad) == {}


@pytest.mark.parametrize("domain", DOMAINS)
def test_a_domain_imports_the_core_and_only_the_tooling_leaves(domain):
    def bad(module: str) -> bool:
        other_domain = module.startswith(DOMAINS) and not module.startswith(domain)
        tooling = module.startswith(TOOLING) and module not in TOOLING_FOR_DOMAINS
        return other_domain or tooling

    files = sorted((PACKAGE / domain.split(".")[1]).rglob("*.py"))
    assert files and _offenders(files, bad) == {}


def test_the_tooling_leaves_import_no_domain():
    files = [
        PACKAGE / (name.split(".", 1)[1].replace(".", "/") + ".py") for name in TOOLING_FOR_DOMAINS
    ]
    assert _offenders(files, lambda m: m.startswith(DOMAINS)) == {}


@pytest.mark.parametrize("layer", ["experiments", "analysis"])
def test_no_tooling_below_the_cli_imports_it(layer):
    files = sorted((PACKAGE / layer).rglob("*.py"))
    assert files and _offenders(files, lambda m: m.startswith("dve_rllib.cli")) == {}


def test_the_default_spec_loads_no_domain_until_it_builds():
    loaded = modules_loaded_by("import dve_rllib.models.spec\nimport dve_rllib.algorithms")
    assert not [m for m in loaded if m.startswith(DOMAINS)], sorted(loaded)
