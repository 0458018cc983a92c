"""The plain parts import no Ray; registration is one explicit call."""

import subprocess
import sys

import pytest

#: Modules that must stay free of Ray (and so of RLlib and Tune).
RAY_FREE = (
    "dve_rllib",
    "dve_rllib.losses",
    "dve_rllib.models.value_heads",
    "dve_rllib.models.columns",
    "dve_rllib.metrics",
    "dve_rllib.variants",
    "dve_rllib.envs",
    "dve_rllib.tuned_examples",
)


def _ray_modules_after_import(module: str) -> list[str]:
    # A fresh interpreter: this one has Ray loaded already by other tests.
    code = (
        f"import sys, {module}; "
        "print(sorted(m for m in sys.modules if m == 'ray' or m.startswith('ray.')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    return eval(out)  # a printed list of str


@pytest.mark.parametrize("module", RAY_FREE)
def test_module_imports_no_ray(module):
    assert _ray_modules_after_import(module) == []


def test_the_algorithm_package_imports_rllib_and_registers():
    # The control: the check above would see RLlib if it were imported.
    code = (
        "import dve_rllib.algorithms; "
        "from ray.tune.registry import ENV_CREATOR, TRAINABLE_CLASS, _global_registry; "
        "print(_global_registry.contains(TRAINABLE_CLASS, 'DVEPPO'), "
        "_global_registry.contains(ENV_CREATOR, 'procgen'), "
        "_global_registry.contains(ENV_CREATOR, 'dve_testbed'))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.split()
    assert out == ["True", "True", "True"]


def test_package_attributes_load_lazily():
    import dve_rllib

    assert dve_rllib.DVEPPOConfig.__name__ == "DVEPPOConfig"
    assert dve_rllib.DVEPPO.__name__ == "DVEPPO"
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        dve_rllib.nope  # noqa: B018


@pytest.mark.parametrize(
    "module, forbidden",
    [
        ("dve_rllib.algorithms", ("dve_rllib.analysis", "dve_rllib.cli")),  # training
        ("dve_rllib.envs", ("dve_rllib.models", "dve_rllib.algorithms")),
        ("dve_rllib.analysis.results", ("dve_rllib.cli",)),
        ("dve_rllib.analysis.testbed_study", ("dve_rllib.cli",)),
    ],
)
def test_layers_import_only_downwards(module, forbidden):
    code = (
        f"import sys, {module}; print(sorted(m for m in sys.modules if m.startswith('dve_rllib')))"
    )
    loaded = eval(
        subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True
        ).stdout
    )
    assert not [m for m in loaded if m.startswith(forbidden)], loaded
