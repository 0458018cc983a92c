"""The private RLlib (and Ray) names the project uses, with what each is for.

:data:`PRIVATE_NAMES` lists them (the names with no public API, checked on
``RLLIB_VERSION_CHECKED``); the functions below are the accessors of the private
reads. ``tests/test_rllib_private.py`` checks every entry against the installed
RLlib. Adding a name: one :class:`PrivateName` entry (and an accessor, for a read);
an override of a private hook says so in a comment.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

#: The RLlib version every entry was checked on.
RLLIB_VERSION_CHECKED = "2.60.1"


@dataclass(frozen=True)
class PrivateName:
    """One private name: where RLlib defines it, how the project uses it, and why."""

    #: Dotted path of the class or module that defines it.
    owner: str
    name: str
    #: "hook": a method a project class overrides (or calls, through an accessor
    #: below); "property": a property it
    #: overrides; "attribute": an instance attribute it reads (set in the owner's
    #: source as ``self.<name>``); "constant": a module attribute it imports.
    kind: str
    #: The project file(s) that use it.
    used_by: str
    why: str
    #: For a hook: the parameters the override takes from RLlib's call.
    parameters: tuple[str, ...] = ()


PRIVATE_NAMES: tuple[PrivateName, ...] = (
    PrivateName(
        "ray.rllib.core.learner.learner.Learner",
        "_make_batch_if_necessary",
        "hook",
        "dve_rllib/algorithms/phase_timers.py",
        "times the learner connector pipeline (episodes to the train batch); "
        "update() spans the minibatch updates too",
        ("training_data",),
    ),
    PrivateName(
        "ray.rllib.core.learner.torch.torch_learner.TorchLearner",
        "_uncompiled_update",
        "hook",
        "dve_rllib/algorithms/phase_timers.py",
        "times one minibatch update (forward, loss, backward, clipping, step)",
        ("batch",),
    ),
    PrivateName(
        "ray.rllib.core.learner.learner.Learner",
        "_create_iterator_if_necessary",
        "hook",
        "dve_rllib/algorithms/ppo2_learner.py",
        "replaces RLlib's minibatch iterator with ppo2's (minibatches.py)",
        ("training_data", "num_epochs", "minibatch_size", "shuffle_batch_per_epoch"),
    ),
    PrivateName(
        "ray.rllib.algorithms.algorithm_config.AlgorithmConfig",
        "_model_config_auto_includes",
        "property",
        "dve_rllib/algorithms/ppo2.py, dve_rllib/algorithms/dve_config.py",
        "passes config options (dve_num_heads, values_from_rollout, ...) to the "
        "RLModule's model_config, as RLlib's own configs do",
    ),
    PrivateName(
        "ray.rllib.core.learner.learner.Learner",
        "_learner_connector",
        "attribute",
        "dve_rllib/algorithms/ppo2_learner.py (learner_connector())",
        "PPO's learner adds its GAE piece in build(); ppo2's learner swaps it for "
        "its own there and prepends the reward piece",
    ),
    PrivateName(
        "ray.rllib.utils.minibatch_utils.MiniBatchCyclicIterator",
        "_batch",
        "attribute",
        "dve_rllib/algorithms/ppo2_learner.py (iterator_batch())",
        "the train batch RLlib prepared (connector, module filter, slicing mode), "
        "cut into ppo2's minibatches instead",
    ),
    PrivateName(
        "ray.rllib.policy.sample_batch.SampleBatch",
        "_slice_seq_lens_in_B",
        "attribute",
        "dve_rllib/algorithms/minibatches.py (slices_by_sequence())",
        "whether a batch's rows are sequences (RLlib sets it for zero-padded "
        "recurrent batches; its setters are public, its getter is not)",
    ),
    PrivateName(
        "ray._common.deprecation",
        "DEPRECATED_VALUE",
        "constant",
        "dve_rllib/experiments/schema.py (deprecated_value())",
        "the value RLlib's configs give retired keys, to tell them from settings",
    ),
    PrivateName(
        "ray._private.worker",
        "_post_init_hooks",
        "constant",
        "dve_rllib/__init__.py (run_after_each_ray_init())",
        "register() registers its names again for each later Ray job of the driver; "
        "Tune's registry uses the same list to flush itself",
    ),
    PrivateName(
        "ray.tune.registry._Registry",
        "_prefix",
        "attribute",
        "dve_rllib/__init__.py (key_tune_registry_by_this_job())",
        "Tune keys its registry by the job id it saw first and keeps it after "
        "ray.shutdown(); the workers of a later job look under their own job id",
    ),
    PrivateName(
        "ray.tune.registry",
        "_global_registry",
        "constant",
        "dve_rllib/experiments/build.py, dve_rllib/algorithms/env_probe.py (tune_env_creator())",
        "Tune has no public lookup of a registered env creator; RLlib's env "
        "runners make the same calls",
    ),
    PrivateName(
        "ray._private.ray_constants",
        "ENABLE_RAY_CLUSTER",
        "constant",
        "dve_rllib/local_ray/head.py (loopback_environment(), only if Ray is imported already)",
        "Ray reads RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER into it once, at import; a "
        "process that imported Ray before would still leave loopback",
    ),
    PrivateName(
        "ray._raylet",
        "Config",
        "constant",
        "dve_rllib/local_ray/head.py (_refresh_ray_auth_settings(), if Ray is imported)",
        "re-reads RAY_AUTH_MODE set after Ray's import (Config.initialize)",
    ),
    PrivateName(
        "ray._raylet",
        "AuthenticationTokenLoader",
        "constant",
        "dve_rllib/local_ray/head.py (_refresh_ray_auth_settings(), if Ray is imported)",
        "drops the token Ray cached before the project set RAY_AUTH_TOKEN_PATH",
    ),
    PrivateName(
        "ray.tune.Tuner",
        "_local_tuner",
        "attribute",
        "dve_rllib/experiments/runner.py (restored_run_config())",
        "the RunConfig that Tuner.restore unpickled, so that a resumed run gets "
        "the project's reporter and trial watch (no public accessor)",
    ),
    PrivateName(
        "ray.tune.progress_reporter.CLIReporter",
        "_progress_str",
        "hook",
        "dve_rllib/experiments/progress.py (progress_table())",
        "the progress table CLIReporter.report prints; the project's reporter "
        "calls it and rewrites the 'Result logdir' line to the storage path",
        ("trials", "done"),
    ),
)


# --- accessors of the private reads -------------------------------------------------
# Ray is imported inside them: the package root imports this module and stays Ray-free.


def learner_connector(learner: Any) -> Any:
    """The learner's connector pipeline (``Learner._learner_connector``), or None."""
    return learner._learner_connector


def iterator_batch(iterator: Any) -> Any:
    """The MultiAgentBatch a ``MiniBatchCyclicIterator`` cuts (``._batch``)."""
    return iterator._batch


def slices_by_sequence(sample_batch: Any) -> bool:
    """Whether a SampleBatch's rows are sequences (``._slice_seq_lens_in_B``)."""
    return bool(getattr(sample_batch, "_slice_seq_lens_in_B", False))


def deprecated_value() -> Any:
    """RLlib's marker of a retired config key (``ray._common.deprecation.DEPRECATED_VALUE``)."""
    from ray._common.deprecation import DEPRECATED_VALUE

    return DEPRECATED_VALUE


def tune_env_creator(name: str) -> Any:
    """The env creator registered with Tune under ``name``, or None."""
    from ray.tune.registry import ENV_CREATOR, _global_registry

    if not _global_registry.contains(ENV_CREATOR, name):
        return None
    return _global_registry.get(ENV_CREATOR, name)


def run_after_each_ray_init(hook: Any) -> None:
    """Runs ``hook()`` after every later ``ray.init`` of this process (once per hook).

    First in Ray's list, so before Tune flushes the names registered while
    disconnected (``ray._private.worker._post_init_hooks``).
    """
    from ray._private import worker

    if hook not in worker._post_init_hooks:
        worker._post_init_hooks.insert(0, hook)


def key_tune_registry_by_this_job() -> None:
    """Keys Tune's registry by the current Ray job (``_global_registry._prefix``).

    Tune caches the job id of the first job it saw; a later job's workers look
    its names up under their own job id and would not find them.
    """
    import ray
    from ray.tune.registry import _global_registry

    if ray.is_initialized():
        _global_registry._prefix = ray.get_runtime_context().get_job_id()


def restored_run_config(tuner: Any) -> Any:
    """The live RunConfig of a restored ``Tuner`` (``Tuner._local_tuner``), or None."""
    internal = getattr(tuner, "_local_tuner", None)
    getter = getattr(internal, "get_run_config", None)
    return getter() if callable(getter) else None


def progress_table(reporter: Any, trials: Any, done: bool, *sys_info: str) -> str:
    """The progress table a ``CLIReporter`` prints (``CLIReporter._progress_str``)."""
    return reporter._progress_str(trials, done, *sys_info)
