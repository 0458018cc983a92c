"""Every private RLlib name in dve_rllib/rllib_private.py still exists in the installed RLlib."""

from __future__ import annotations

import importlib
import inspect
import warnings

import pytest
import ray

from dve_rllib import rllib_private
from dve_rllib.rllib_private import PRIVATE_NAMES, PrivateName

IDS = [f"{entry.owner.rsplit('.', 1)[-1]}.{entry.name}" for entry in PRIVATE_NAMES]


def _resolve(path: str):
    """The class or module at a dotted path (module path, then attributes)."""
    parts = path.split(".")
    for split in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:split]))
        except ImportError:
            continue
        for attr in parts[split:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(path)


def _moved(entry: PrivateName, what: str) -> str:
    return (
        f"RLlib moved the private name {entry.owner}.{entry.name} ({entry.kind}, used by "
        f"{entry.used_by}: {entry.why}): {what}. Checked on RLlib "
        f"{rllib_private.RLLIB_VERSION_CHECKED}, installed {ray.__version__}; "
        "find its replacement and update dve_rllib/rllib_private.py."
    )


@pytest.mark.parametrize("entry", PRIVATE_NAMES, ids=IDS)
def test_private_name_still_exists(entry: PrivateName):
    try:
        owner = _resolve(entry.owner)
    except (ImportError, AttributeError) as err:
        pytest.fail(_moved(entry, f"{entry.owner} does not import ({err})"))
    if entry.kind == "constant":
        assert hasattr(owner, entry.name), _moved(entry, "the module has no such attribute")
    elif entry.kind == "hook":
        method = inspect.getattr_static(owner, entry.name, None)
        assert callable(method), _moved(entry, "the class has no such method")
        parameters = inspect.signature(method).parameters
        missing = [name for name in entry.parameters if name not in parameters]
        assert not missing, _moved(entry, f"its signature {parameters} lacks {missing}")
    elif entry.kind == "property":
        prop = inspect.getattr_static(owner, entry.name, None)
        assert isinstance(prop, property), _moved(entry, "the class has no such property")
    elif entry.kind == "attribute":
        source = "".join(
            inspect.getsource(cls) for cls in owner.__mro__ if cls.__module__.startswith("ray.")
        )
        assert f"self.{entry.name} =" in source or f"self.{entry.name}:" in source, _moved(
            entry, "no method of the class sets it any more"
        )
    else:
        pytest.fail(f"unknown kind {entry.kind!r} of {entry.owner}.{entry.name}")


def test_every_overridden_hook_is_listed():
    """The project classes override exactly the listed private hooks (no unlisted one)."""
    from dve_rllib.algorithms import DVEIMPALAConfig, DVEPPOConfig
    from dve_rllib.algorithms.dve_learners import DVEIMPALATorchLearner, DVEPPOTorchLearner

    listed = {entry.name for entry in PRIVATE_NAMES if entry.kind in ("hook", "property")}
    classes = (DVEPPOTorchLearner, DVEIMPALATorchLearner, DVEPPOConfig, DVEIMPALAConfig)
    for cls in classes:
        for klass in cls.__mro__:
            if not klass.__module__.startswith("dve_rllib"):
                continue
            for name, value in vars(klass).items():
                is_method = callable(value) or isinstance(value, property)
                if is_method and name.startswith("_") and not name.startswith("__"):
                    overrides_rllib = any(
                        name in vars(base)
                        for base in cls.__mro__
                        if base.__module__.startswith("ray.")
                    )
                    if overrides_rllib:
                        assert name in listed, f"{klass.__qualname__}.{name} is not listed"


def test_the_accessors_read_the_names_on_real_objects():
    from ray.rllib.policy.sample_batch import MultiAgentBatch, SampleBatch
    from ray.rllib.utils.minibatch_utils import MiniBatchCyclicIterator

    sample = SampleBatch({"obs": [1, 2, 3, 4]})
    assert rllib_private.slices_by_sequence(sample) is False
    sample.enable_slicing_by_batch_id()
    assert rllib_private.slices_by_sequence(sample) is True
    batch = MultiAgentBatch({"p": SampleBatch({"obs": [1, 2, 3, 4]})}, 4)
    iterator = MiniBatchCyclicIterator(batch, minibatch_size=2, num_epochs=1)
    assert rllib_private.iterator_batch(iterator) is batch
    assert rllib_private.deprecated_value() == -1
    assert rllib_private.tune_env_creator("no-such-env-registered") is None


def test_the_checked_version_is_the_installed_one_or_a_warning():
    if ray.__version__ != rllib_private.RLLIB_VERSION_CHECKED:
        warnings.warn(
            f"RLlib {ray.__version__} installed; dve_rllib/rllib_private.py was checked on "
            f"{rllib_private.RLLIB_VERSION_CHECKED}",
            stacklevel=1,
        )
