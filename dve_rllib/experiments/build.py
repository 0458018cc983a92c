"""From an `ExperimentSpec` to a `PreparedExperiment`: RLlib's algorithm, env and config.

Everything RLlib, Tune and gymnasium can check without Ray running is checked
here, and their messages are wrapped in one `ExperimentError` naming the file,
experiment, key and value: the algorithm name (Tune's registry), the env
(Tune's registry or gymnasium), the config keys and values (`ConfigSchema`,
then `AlgorithmConfig.validate` on a variant per search-space candidate) and
the scheduler's arguments (`tune.create_scheduler` drops unknown ones).
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import importlib
import inspect
import logging
import math
import warnings
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import dve_rllib
from dve_rllib import rllib_private
from dve_rllib.experiments.env_configs import absolute_env_paths, check_env_config
from dve_rllib.experiments.errors import ExperimentError, first_line, suggest
from dve_rllib.experiments.files import ExperimentSpec, resolve_storage_path
from dve_rllib.experiments.schema import (
    ConfigSchema,
    check_config_keys,
    check_minimums,
    floats_where_floats,
)
from dve_rllib.experiments.search_spaces import (
    config_variants,
    grid_sizes,
    searched_keys,
    to_tune_search_space,
)

# Ray, RLlib and gymnasium are imported inside the functions: the `rllib`
# parser imports this module and stays Ray-free.
if TYPE_CHECKING:
    from ray.rllib.algorithms.algorithm import Algorithm
    from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
    from ray.tune.schedulers import TrialScheduler

DEFAULT_METRIC = "env_runners/episode_return_mean"
DEFAULT_MODE = "max"

#: Scheduler names people use that Tune's `SCHEDULER_IMPORT` spells otherwise.
SCHEDULER_ALIASES = {"asha": "async_hyperband"}

#: What `dve_rllib.register()` adds to Tune's registry, for suggestions (tested).
DVE_ALGORITHMS = ("DVEPPO", "DVEIMPALA", "SAVN")
DVE_ENVS = ("procgen", "dve_testbed")


def resolve_algorithm(run: str, where: str) -> type[Algorithm]:
    """The RLlib Algorithm class that Tune's registry knows under `run`."""
    from ray.rllib.algorithms.algorithm import Algorithm
    from ray.rllib.algorithms.registry import ALGORITHMS
    from ray.tune.error import TuneError
    from ray.tune.registry import get_trainable_cls

    dve_rllib.register()
    try:
        algo_cls = get_trainable_cls(run)
    except TuneError:
        known = sorted(
            {*ALGORITHMS, *DVE_ALGORITHMS} - {k for k in ALGORITHMS if k.startswith("_")}
        )
        close = difflib.get_close_matches(run, known, n=3, cutoff=0.5)
        hint = f"; did you mean {' or '.join(map(repr, close))}?" if close else ""
        raise ExperimentError(
            f"{where}: unknown algorithm 'run: {run}'{hint} Known: {', '.join(known)}"
        ) from None
    if not (isinstance(algo_cls, type) and issubclass(algo_cls, Algorithm)):
        raise ExperimentError(
            f"{where}: 'run: {run}' is a Tune trainable but not an RLlib Algorithm"
        )
    return algo_cls


def check_env(env: str, where: str) -> None:
    """Checks that RLlib's env runners can make `env` from its name.

    They take the creator registered with Tune (`tune.register_env`), else
    hand the name to gymnasium, which also accepts 'module:EnvId' (importing
    the module) and a version-less id (its latest version).
    """
    import gymnasium
    from gymnasium.envs.registration import find_highest_version, parse_env_id

    dve_rllib.register()
    if tune_env_creator(env) is not None:
        return
    module, _, env_id = env.rpartition(":")
    if module:
        try:
            importlib.import_module(module)
        except ImportError as err:
            raise ExperimentError(
                f"{where}: 'env: {env}': cannot import module {module!r} ({err})"
            ) from None
    try:
        gymnasium.spec(env_id)
        return
    except gymnasium.error.Error as err:
        problem = str(err).rstrip(".")
        try:
            namespace, name, version = parse_env_id(env_id)
        except gymnasium.error.Error:
            pass
        else:
            if version is None and find_highest_version(namespace, name) is not None:
                return
    close = difflib.get_close_matches(env_id, DVE_ENVS, n=2, cutoff=0.6)
    hint = f"; did you mean {' or '.join(map(repr, close))}?" if close else ""
    raise ExperimentError(
        f"{where}: unknown environment 'env: {env}'{hint} (gymnasium: {problem}.) It must be "
        "registered with ray.tune.register_env (as dve_rllib registers "
        f"{' and '.join(DVE_ENVS)}) or be a gymnasium id, optionally 'module:EnvId'"
    )


def tune_env_creator(name: str) -> Callable[..., Any] | None:
    """The env creator registered with Tune under `name`, or None.

    Tune has no public lookup; RLlib's env runners make the same calls on
    Tune's private registry (`dve_rllib.rllib_private.tune_env_creator`).
    """
    return rllib_private.tune_env_creator(name)


def build_algorithm_config(
    algo_cls: type[Algorithm], env: str, config: Mapping[str, Any]
) -> AlgorithmConfig:
    """`algo_cls`'s default config updated from a classic config dict.

    Goes through `AlgorithmConfig.update_from_dict`, the same path the
    Algorithm takes for the dict Tune hands each trial, so what is validated
    here is what the trial runs. `model_config` is a read-only property there
    and is set with `rl_module(model_config=...)` (replacing, as that does).
    Search spaces survive as values: `update_from_dict` stores them, and
    `to_dict()` deep-copies them for Tune to resolve.
    """
    overrides = copy.deepcopy(dict(config))
    model_config = overrides.pop("model_config", None)
    algo_config = algo_cls.get_default_config()
    try:
        algo_config.update_from_dict(overrides)
    except (ValueError, TypeError, AttributeError, ImportError) as err:
        key = _failing_key(algo_cls, overrides)
        raise ExperimentError(f"config key {key!r}: {first_line(err)}") from None
    if model_config is not None:
        algo_config.rl_module(model_config=model_config)
    algo_config.environment(env)
    return algo_config


def _failing_key(algo_cls: type[Algorithm], overrides: Mapping[str, Any]) -> str:
    """The key whose `update_from_dict` raises (keys are mostly independent)."""
    for key, value in overrides.items():
        try:
            algo_cls.get_default_config().update_from_dict({key: copy.deepcopy(value)})
        except (ValueError, TypeError, AttributeError, ImportError):
            return key
    return ", ".join(overrides)


@dataclasses.dataclass
class PreparedExperiment:
    """An experiment ready for `tune.Tuner`: everything resolved and validated."""

    spec: ExperimentSpec
    algo_cls: type[Algorithm]
    algo_config: AlgorithmConfig  # searched values are Tune search spaces
    searched: list[str]  # '/'-joined keys of the searched values in Result.config
    storage_path: str
    scheduler: TrialScheduler | None
    resources: dict[str, float]  # what one trial needs at most, over the searched values

    @property
    def metric(self) -> str:
        return self.spec.metric or DEFAULT_METRIC

    @property
    def mode(self) -> str:
        return self.spec.mode or DEFAULT_MODE

    @property
    def ranks_in_tune(self) -> bool:
        """Whether metric and mode go to Tune's TuneConfig: when given, or a scheduler needs them.

        There Tune fails a trial whose result lacks the metric, and RLlib
        reports no episode return before the first episode ends.
        """
        return (
            self.spec.metric is not None or self.spec.mode is not None or self.scheduler is not None
        )


def prepare_experiment(spec: ExperimentSpec) -> PreparedExperiment:
    """Resolves and validates everything RLlib can check without Ray running.

    Runs the algorithm config's own `validate()` on a representative config
    and on one variant per search-space candidate, so a bad grid value is
    reported now and not after a cluster start.
    """
    where = spec.where
    check_trial_count(spec)
    with _quiet_rllib():
        algo_cls = resolve_algorithm(spec.run, where)
        check_env(spec.env, where)
        schema = ConfigSchema.for_algorithm(algo_cls)
        check_config_keys(spec.config, schema, where)
        check_minimums(spec.config, where)
        # The trial gets the env_config's paths absolute (it runs in its own directory).
        config = floats_where_floats(absolute_env_paths(spec.env, spec.config), schema)
        resources: dict[str, float] = {}
        for path, value, variant in config_variants(config):
            with_value = f" (with {path}={value!r})" if path else ""
            try:
                check_env_config(spec.env, variant, where)
            except ExperimentError as err:
                raise ExperimentError(f"{err}{with_value}") from None
            try:
                concrete = build_algorithm_config(algo_cls, spec.env, variant)
            except ExperimentError as err:
                raise ExperimentError(f"{where}: {err}{with_value}") from None
            try:
                concrete.validate()
            except (ValueError, ImportError) as err:
                raise ExperimentError(
                    f"{where}: {algo_cls.__name__} rejects the config{with_value}: "
                    f"{_strip_rllib_hint(err)}"
                ) from None
            request = algo_cls.default_resource_request(concrete).required_resources
            for name, amount in request.items():
                resources[name] = max(amount, resources.get(name, 0.0))
        algo_config = build_algorithm_config(algo_cls, spec.env, to_tune_search_space(config))
    return PreparedExperiment(
        spec=spec,
        algo_cls=algo_cls,
        algo_config=algo_config,
        searched=searched_keys(algo_config.to_dict()),
        storage_path=resolve_storage_path(spec.storage_path),
        scheduler=_create_scheduler(spec),
        resources=resources,
    )


#: The most trials one experiment may have (num_samples times the grid's
#: size). Tune builds every trial up front: far more would never start.
MAXIMUM_TRIALS = 100_000


def check_trial_count(spec: ExperimentSpec) -> None:
    """ExperimentError if num_samples times the grid_search sizes exceeds `MAXIMUM_TRIALS`."""
    sizes = grid_sizes(spec.config)
    total = spec.num_samples * math.prod(sizes)
    if total > MAXIMUM_TRIALS:
        grids = " x ".join(map(str, sizes)) or "1"
        raise ExperimentError(
            f"{spec.where}: 'num_samples' {spec.num_samples} x grid_search sizes {grids} makes "
            f"{total} trials; at most {MAXIMUM_TRIALS} are allowed (lower num_samples or the grids)"
        )


def _create_scheduler(spec: ExperimentSpec) -> TrialScheduler | None:
    """The experiment's Tune scheduler, its arguments checked by name.

    `tune.create_scheduler` silently drops arguments the scheduler does not
    take, so a misspelt `grace_period` would go unnoticed.
    """
    if spec.scheduler is None:
        return None
    from ray.tune.schedulers import SCHEDULER_IMPORT

    name, kwargs = spec.scheduler
    where = f"{spec.where}: scheduler {name!r}"
    key = SCHEDULER_ALIASES.get(name.lower(), name.lower())
    if key not in SCHEDULER_IMPORT:
        raise ExperimentError(
            f"{where}: unknown scheduler{suggest(key, SCHEDULER_IMPORT)}; "
            f"known: {', '.join(SCHEDULER_IMPORT)}"
        )
    scheduler_cls = SCHEDULER_IMPORT[key]
    try:
        if inspect.isfunction(scheduler_cls):  # an importer of an optional dependency
            scheduler_cls = scheduler_cls()
        accepted = set(inspect.signature(scheduler_cls).parameters) - {"metric", "mode"}
        unknown = sorted(set(kwargs) - accepted)
        if unknown:
            raise ExperimentError(
                f"{where}: unknown argument {unknown[0]!r}{suggest(unknown[0], accepted)}; "
                f"it takes {', '.join(sorted(accepted)) or 'no arguments'}"
            )
        return scheduler_cls(**kwargs)
    except (ValueError, TypeError, ImportError, AssertionError) as err:  # Tune asserts its args
        if isinstance(err, ExperimentError):
            raise
        raise ExperimentError(f"{where}: {first_line(err)}") from None


@contextmanager
def _quiet_rllib() -> Iterator[None]:
    """Silences RLlib's warnings while the driver builds throw-away configs.

    Each trial builds the config again and logs the same warnings where they
    belong; here they would only bury an error message.
    """
    import ray.rllib  # noqa: F401  (its import sets the logger's level; do that first)

    rllib_logger = logging.getLogger("ray.rllib")
    level = rllib_logger.level
    rllib_logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        rllib_logger.setLevel(level)


def _strip_rllib_hint(err: BaseException) -> str:
    """RLlib's message without its 'to suppress all validation errors' advice."""
    text = str(err).strip()
    return text.split("\nTo suppress all validation errors", 1)[0].strip()
