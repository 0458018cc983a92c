"""The plain parts import no Ray; registration is one explicit call."""

import pytest

from tests.fresh_interpreter import modules_loaded_by, top_level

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


@pytest.mark.parametrize("module", RAY_FREE)
def test_module_imports_no_ray(module):
    assert top_level(modules_loaded_by(f"import {module}"), ("ray",)) == []


def test_the_algorithm_package_imports_rllib_and_registers():
    # The control: the check above would see RLlib if it were imported. The
    # registration is asserted in the child, so a failure is its traceback.
    code = (
        "import dve_rllib.algorithms\n"
        "from ray.tune.registry import ENV_CREATOR, TRAINABLE_CLASS, _global_registry\n"
        "assert _global_registry.contains(TRAINABLE_CLASS, 'DVEPPO')\n"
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
        ("dve_rllib.algorithms", ("dve_rllib.analysis", "dve_rllib.cli")),  # training
        ("dve_rllib.envs", ("dve_rllib.models", "dve_rllib.algorithms")),
        ("dve_rllib.analysis.results", ("dve_rllib.cli",)),
        ("dve_rllib.analysis.testbed_study", ("dve_rllib.cli",)),
    ],
)
def test_layers_import_only_downwards(module, forbidden):
    loaded = sorted(m for m in modules_loaded_by(f"import {module}") if m.startswith("dve_rllib"))
    assert not [m for m in loaded if m.startswith(forbidden)], loaded
