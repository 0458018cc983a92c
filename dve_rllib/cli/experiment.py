"""Classic RLlib experiment YAML: parsing, validation and conversion for Ray Tune.

Ray 2.60 deleted the `rllib` CLI and with it the code that read experiment
files such as::

    plunder-dve:
      env: procgen_dve
      run: DVEPPO
      stop: {num_env_steps_sampled_lifetime: 25000000}
      checkpoint_config: {checkpoint_frequency: 50, checkpoint_at_end: true}
      config:
        lr: {grid_search: [5.0e-4, 2.5e-4]}
        env_config: {env_name: plunder, num_levels: 500}

This module turns such a file into validated `ExperimentSpec`s and, for each,
an RLlib `AlgorithmConfig` whose searched values are Ray Tune search spaces.
Everything that can be wrong with a file is reported here, as one
`ExperimentError` naming the file, experiment, key, value and what is allowed,
before Ray is started or anything is written: a typo must not cost a cluster
start-up or leave an empty results directory behind.

Two layers, so that parsing stays fast and testable without Ray:

* pure Python (`load_yaml`, `parse_experiments`, `deep_merge`,
  `apply_overrides`, search-space checks, `check_config_keys`);
* RLlib-aware (`resolve_algorithm`, `check_env`, `ConfigSchema.for_algorithm`,
  `prepare_experiment`), which import Ray and RLlib inside the functions.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import importlib
import inspect
import json
import logging
import os
import re
import warnings
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

if TYPE_CHECKING:
    from ray.rllib.algorithms.algorithm import Algorithm
    from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
    from ray.tune.schedulers import TrialScheduler

DEFAULT_METRIC = "env_runners/episode_return_mean"
DEFAULT_MODE = "max"
DEFAULT_STORAGE_PATH = "~/ray_results"

#: Keys an experiment may have (the classic `tune.Experiment` spec subset that
#: makes sense for RLlib) -> what the value must be, for error messages.
EXPERIMENT_KEYS: dict[str, str] = {
    "env": "an environment name registered with Tune or gymnasium",
    "run": "an algorithm name, e.g. PPO or DVEPPO",
    "stop": "a mapping of result keys to numbers",
    "config": "a mapping of AlgorithmConfig keys to values",
    "checkpoint_config": "a mapping of tune.CheckpointConfig fields",
    "num_samples": "an integer >= 1",
    "storage_path": "a directory path or URI",
    "checkpoint_freq": "an integer >= 0",
    "checkpoint_at_end": "true or false",
    "keep_checkpoints_num": "an integer >= 1 or null",
    "max_failures": "an integer >= -1 (-1: retry forever)",
    "scheduler": "a scheduler name or a mapping {type: NAME, ...arguments}",
    "metric": "a result key, e.g. env_runners/episode_return_mean",
    "mode": "'max' or 'min'",
}

#: Pre-Ray-2.7 spellings whose new name difflib would not find.
RENAMED_EXPERIMENT_KEYS = {"local_dir": "storage_path"}

#: Classic top-level checkpoint keys -> their `tune.CheckpointConfig` field.
LEGACY_CHECKPOINT_KEYS = {
    "checkpoint_freq": "checkpoint_frequency",
    "checkpoint_at_end": "checkpoint_at_end",
    "keep_checkpoints_num": "num_to_keep",
}

#: Public fields of `tune.CheckpointConfig` (Ray 2.60) -> what is allowed.
CHECKPOINT_FIELDS: dict[str, str] = {
    "checkpoint_frequency": "an integer >= 0",
    "checkpoint_at_end": "true or false",
    "num_to_keep": "an integer >= 1 or null",
    "checkpoint_score_attribute": "a result key or null",
    "checkpoint_score_order": "'max' or 'min'",
}

#: Search-space markers inside `config` -> what their argument must be.
SEARCH_SPACE_KEYS: dict[str, str] = {
    "grid_search": "a non-empty list of values",
    "choice": "a non-empty list of values",
    "uniform": "[low, high] numbers with low < high",
    "loguniform": "[low, high] numbers with 0 < low < high",
    "randint": "[low, high] integers with low < high (high is exclusive)",
}

#: Scheduler names people use that Tune's `SCHEDULER_IMPORT` spells otherwise.
SCHEDULER_ALIASES = {"asha": "async_hyperband"}

#: Old config keys that `AlgorithmConfig.update_from_dict` translates through
#: `_translate_special_keys`; `ConfigSchema` keeps those the installed RLlib
#: still translates.
LEGACY_CONFIG_ALIASES = (
    "callbacks",
    "create_env_on_driver",
    "custom_eval_function",
    "framework",
    "input",
    "lambda",
    "num_cpus_for_driver",
    "num_workers",
)

#: Config keys `update_from_dict` handles itself rather than by `setattr`.
#: `model_config` is a read-only property there, so it goes through
#: `AlgorithmConfig.rl_module(model_config=...)` instead (see
#: `build_algorithm_config`).
SPECIAL_CONFIG_KEYS = ("multiagent", "model_config")


class ExperimentError(ValueError):
    """A problem with an experiment file or a command-line override.

    The message is complete and meant for the user as is: it names where the
    problem is and what is allowed.
    """


@dataclasses.dataclass(frozen=True)
class ExperimentSpec:
    """One validated experiment of an experiment file.

    `config` is the plain YAML mapping, search-space markers included;
    `checkpoint` holds `tune.CheckpointConfig` keyword arguments (the classic
    top-level checkpoint keys already folded in); `scheduler` is a
    `(name, keyword arguments)` pair for `ray.tune.create_scheduler`.
    """

    name: str
    source: str
    env: str
    run: str
    stop: dict[str, float]
    config: dict[str, Any]
    num_samples: int = 1
    storage_path: str | None = None
    checkpoint: dict[str, Any] = dataclasses.field(default_factory=dict)
    max_failures: int = 0
    scheduler: tuple[str, dict[str, Any]] | None = None
    metric: str | None = None
    mode: str | None = None

    @property
    def where(self) -> str:
        """Prefix for messages about this experiment."""
        return f"{self.source}: experiment '{self.name}'"


# --------------------------------------------------------------------------
# Loading YAML and JSON
# --------------------------------------------------------------------------


class _Loader(yaml.SafeLoader):
    """SafeLoader that reads `1e-4` as a float and rejects duplicate keys.

    PyYAML implements YAML 1.1, where a float needs a dot: `lr: 1e-4` would be
    the *string* '1e-4', which RLlib then rejects far from the file. A
    duplicated key (two `config:` blocks) would silently drop the first one.
    """


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.VERBOSE,
    ),
    list("-+0123456789."),
)


def _construct_mapping_without_duplicates(loader: _Loader, node: yaml.MappingNode) -> dict:
    seen: set[Any] = set()
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":
            continue  # `<<: *anchor` keys may be overridden, that is their point
        key = loader.construct_object(key_node, deep=True)
        try:
            duplicate = key in seen
        except TypeError:
            continue  # unhashable key: construct_mapping reports it
        if duplicate:
            raise yaml.constructor.ConstructorError(
                "while constructing a mapping",
                node.start_mark,
                f"found duplicate key {key!r}",
                key_node.start_mark,
            )
        seen.add(key)
    loader.flatten_mapping(node)
    return loader.construct_mapping(node, deep=True)


_Loader.add_constructor(
    yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping_without_duplicates
)


def load_yaml(path: str | os.PathLike[str]) -> Any:
    """Reads an experiment file; a missing file or bad YAML is an ExperimentError."""
    path = Path(path)
    try:
        with path.open(encoding="utf-8") as stream:  # a stream names the file in YAML errors
            return yaml.load(stream, Loader=_Loader)
    except FileNotFoundError:
        raise ExperimentError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ExperimentError(f"{path}: is a directory, expected an experiment YAML file") from None
    except yaml.YAMLError as err:
        raise ExperimentError(f"{path}: malformed YAML: {err}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ExperimentError(f"{path}: cannot read: {err}") from None


def parse_json_option(text: str, option: str) -> dict[str, Any]:
    """Parses the JSON object given to a command-line option such as --config."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise ExperimentError(
            f"{option}: invalid JSON ({err.msg} at line {err.lineno} column {err.colno}) "
            f"in {text!r}; expected a JSON object such as "
            "'{\"training_iteration\": 10}'"
        ) from None
    if not isinstance(value, dict):
        raise ExperimentError(f"{option}: expected a JSON object, got {_describe(value)} {text!r}")
    return value


# --------------------------------------------------------------------------
# Parsing experiments
# --------------------------------------------------------------------------


def parse_experiments(data: Any, source: str) -> list[ExperimentSpec]:
    """Validates the structure of a loaded experiment file, one spec per experiment.

    Only what can be checked without RLlib is checked here; names of
    algorithms, environments and config keys are checked by
    `prepare_experiment`.
    """
    if not isinstance(data, dict) or not data:
        got = "an empty file" if data is None else _describe(data)
        raise ExperimentError(
            f"{source}: the top level must map experiment names to experiments "
            f"(name: {{env: ..., run: ..., config: ...}}), got {got}"
        )
    if isinstance(data.get("run"), str) or isinstance(data.get("env"), str):
        raise ExperimentError(
            f"{source}: the top level must map experiment names to experiments, but it "
            "looks like a single experiment; indent it under a name, e.g. 'my-experiment:'"
        )
    specs = []
    for name, body in data.items():
        if not isinstance(name, str):
            raise ExperimentError(
                f"{source}: experiment names must be strings, got {_describe(name)} {name!r}"
            )
        specs.append(_parse_experiment(name, body, source))
    return specs


def _parse_experiment(name: str, body: Any, source: str) -> ExperimentSpec:
    where = f"{source}: experiment '{name}'"
    if not isinstance(body, dict):
        raise ExperimentError(
            f"{where}: must be a mapping with keys such as env, run, stop and config, "
            f"got {_describe(body)} {body!r}"
        )
    for key in body:
        if key not in EXPERIMENT_KEYS:
            raise ExperimentError(
                f"{where}: unknown key {key!r}{_suggest(key, EXPERIMENT_KEYS, RENAMED_EXPERIMENT_KEYS)}; "
                f"allowed keys: {', '.join(EXPERIMENT_KEYS)}"
            )

    config = body.get("config") or {}
    if not isinstance(config, dict):
        raise ExperimentError(
            f"{where}: 'config' must be {EXPERIMENT_KEYS['config']}, "
            f"got {_describe(config)} {config!r}"
        )
    env = body.get("env")
    if env is None:
        env = config.get("env")
    elif "env" in config and config["env"] != env:
        raise ExperimentError(
            f"{where}: 'env' is {env!r} but 'config.env' is {config['env']!r}; give it once"
        )
    if not isinstance(env, str) or not env:
        problem = "has no 'env'" if env is None else f"'env' is {_describe(env)} {env!r}"
        raise ExperimentError(f"{where}: {problem}; 'env' must be {EXPERIMENT_KEYS['env']}")
    config = {k: v for k, v in config.items() if k != "env"}

    run = body.get("run")
    if not isinstance(run, str) or not run:
        problem = "has no 'run'" if run is None else f"'run' is {_describe(run)} {run!r}"
        raise ExperimentError(f"{where}: {problem}; 'run' must be {EXPERIMENT_KEYS['run']}")

    check_search_spaces(config, f"{where}: config")
    return ExperimentSpec(
        name=name,
        source=source,
        env=env,
        run=run,
        stop=validate_stop(body.get("stop") or {}, f"{where}: stop"),
        config=config,
        num_samples=_int_key(body, "num_samples", where, default=1, minimum=1),
        storage_path=_optional_str(body, "storage_path", where),
        checkpoint=_checkpoint_kwargs(body, where),
        max_failures=_int_key(body, "max_failures", where, default=0, minimum=-1),
        scheduler=_scheduler(body.get("scheduler"), where),
        metric=_optional_str(body, "metric", where),
        mode=_mode(body.get("mode"), f"{where}: 'mode'"),
    )


def validate_stop(stop: Any, where: str) -> dict[str, float]:
    """Checks a stop mapping: flat result keys ('a/b' for nesting) -> numbers."""
    if not isinstance(stop, dict):
        raise ExperimentError(
            f"{where}: must be {EXPERIMENT_KEYS['stop']}, got {_describe(stop)} {stop!r}"
        )
    for key, value in stop.items():
        if not isinstance(key, str):
            raise ExperimentError(f"{where}: keys must be result names, got {key!r}")
        if isinstance(value, dict):
            raise ExperimentError(
                f"{where}: {key!r} is a mapping; Tune wants flat keys, write nested result "
                f"keys with '/', e.g. '{key}/{next(iter(value), 'name')}'"
            )
        if not _is_number(value):
            raise ExperimentError(
                f"{where}: {key!r} is {_describe(value)} {value!r}; stop values must be numbers"
            )
    return dict(stop)


def _checkpoint_kwargs(body: dict[str, Any], where: str) -> dict[str, Any]:
    given = body.get("checkpoint_config") or {}
    if not isinstance(given, dict):
        raise ExperimentError(
            f"{where}: 'checkpoint_config' must be {EXPERIMENT_KEYS['checkpoint_config']}, "
            f"got {_describe(given)} {given!r}"
        )
    kwargs = {}
    for key, value in given.items():
        if key not in CHECKPOINT_FIELDS:
            raise ExperimentError(
                f"{where}: unknown checkpoint_config key {key!r}{_suggest(key, CHECKPOINT_FIELDS)}; "
                f"allowed keys: {', '.join(CHECKPOINT_FIELDS)}"
            )
        kwargs[key] = _checkpoint_value(key, value, f"{where}: 'checkpoint_config.{key}'")
    for legacy, field in LEGACY_CHECKPOINT_KEYS.items():
        if legacy not in body:
            continue
        if field in kwargs:
            raise ExperimentError(
                f"{where}: both '{legacy}' and 'checkpoint_config.{field}' are set; give one"
            )
        kwargs[field] = _checkpoint_value(field, body[legacy], f"{where}: '{legacy}'")
    return kwargs


def _checkpoint_value(field: str, value: Any, where: str) -> Any:
    allowed = CHECKPOINT_FIELDS[field]
    ok = {
        "checkpoint_frequency": _is_int(value) and value >= 0,
        "checkpoint_at_end": isinstance(value, bool),
        "num_to_keep": value is None or (_is_int(value) and value >= 1),
        "checkpoint_score_attribute": value is None or isinstance(value, str),
        "checkpoint_score_order": value in ("max", "min"),
    }[field]
    if not ok:
        raise ExperimentError(f"{where} is {_describe(value)} {value!r}; must be {allowed}")
    return value


def _scheduler(value: Any, where: str) -> tuple[str, dict[str, Any]] | None:
    if value is None:
        return None
    if isinstance(value, str):
        return value, {}
    if isinstance(value, dict) and isinstance(value.get("type"), str):
        kwargs = {k: v for k, v in value.items() if k != "type"}
        for key in ("metric", "mode"):
            if key in kwargs:
                raise ExperimentError(
                    f"{where}: set '{key}' at the experiment level, not inside 'scheduler' "
                    "(Tune refuses it in both places, and the CLI ranks trials by it)"
                )
        return value["type"], kwargs
    raise ExperimentError(
        f"{where}: 'scheduler' is {_describe(value)} {value!r}; must be {EXPERIMENT_KEYS['scheduler']}"
    )


def _int_key(body: dict[str, Any], key: str, where: str, *, default: int, minimum: int) -> int:
    value = body.get(key, default)
    if not _is_int(value) or value < minimum:
        raise ExperimentError(
            f"{where}: '{key}' is {_describe(value)} {value!r}; must be {EXPERIMENT_KEYS[key]}"
        )
    return value


def _optional_str(body: dict[str, Any], key: str, where: str) -> str | None:
    value = body.get(key)
    if value is not None and (not isinstance(value, str) or not value):
        raise ExperimentError(
            f"{where}: '{key}' is {_describe(value)} {value!r}; must be {EXPERIMENT_KEYS[key]}"
        )
    return value


def _mode(value: Any, where: str) -> str | None:
    if value is not None and value not in ("max", "min"):
        raise ExperimentError(f"{where} is {value!r}; must be 'max' or 'min'")
    return value


# --------------------------------------------------------------------------
# Overrides from the command line
# --------------------------------------------------------------------------


def deep_merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """Returns `base` updated by `override`, merging nested mappings key by key.

    A search-space marker (`{"grid_search": [...]}` etc.) is a value, not a
    mapping to merge into: `{"lr": {"uniform": [..]}}` over
    `{"lr": {"grid_search": [..]}}` replaces the grid.
    """
    merged = copy.deepcopy(dict(base))
    for key, value in override.items():
        old = merged.get(key)
        if (
            isinstance(old, dict)
            and isinstance(value, dict)
            and not is_search_space(old)
            and not is_search_space(value)
        ):
            merged[key] = deep_merge(old, value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def apply_overrides(
    spec: ExperimentSpec,
    *,
    stop: Mapping[str, Any] | None = None,
    config: Mapping[str, Any] | None = None,
    storage_path: str | None = None,
) -> ExperimentSpec:
    """Applies --stop (replaces), --config (deep-merged) and --storage-path."""
    changes: dict[str, Any] = {}
    if stop is not None:
        changes["stop"] = validate_stop(dict(stop), "--stop")
    if config is not None:
        config = dict(config)
        if "env" in config:
            env = config.pop("env")
            if not isinstance(env, str) or not env:
                raise ExperimentError(
                    f"--config: 'env' is {_describe(env)} {env!r}; must be {EXPERIMENT_KEYS['env']}"
                )
            changes["env"] = env
        merged = deep_merge(spec.config, config)
        check_search_spaces(merged, f"{spec.where}: config (with --config)")
        changes["config"] = merged
    if storage_path is not None:
        changes["storage_path"] = storage_path
    return dataclasses.replace(spec, **changes)


def resolve_storage_path(path: str | None) -> str:
    """Makes a storage path absolute (relative to the working directory).

    URIs such as s3://bucket/dir are left alone; Tune reads those itself. An
    existing non-directory is refused before anything starts.
    """
    path = path or DEFAULT_STORAGE_PATH
    if "://" in path:
        return path
    resolved = os.path.abspath(os.path.expanduser(path))
    if os.path.exists(resolved) and not os.path.isdir(resolved):
        raise ExperimentError(f"storage path {resolved}: exists and is not a directory")
    return resolved


# --------------------------------------------------------------------------
# Search spaces
# --------------------------------------------------------------------------


def is_search_space(value: Any) -> bool:
    """Whether `value` is a search-space marker such as `{"grid_search": [...]}`."""
    return isinstance(value, dict) and len(value) == 1 and next(iter(value)) in SEARCH_SPACE_KEYS


def check_search_spaces(value: Any, where: str) -> None:
    """Checks every search-space marker inside `value` (nested mappings and lists)."""
    for path, node in _walk(value, ()):
        if not isinstance(node, dict):
            continue
        markers = [k for k in node if k in SEARCH_SPACE_KEYS]
        if markers and len(node) > 1:
            raise ExperimentError(
                f"{_format_path(where, path)}: {markers[0]!r} must be the only key of its "
                f"mapping to mark a search space, found also "
                f"{[k for k in node if k != markers[0]]!r}"
            )
        if markers:
            kind, arg = markers[0], node[markers[0]]
            if not _valid_search_arg(kind, arg):
                raise ExperimentError(
                    f"{_format_path(where, path)}: {{{kind}: {arg!r}}} is not a valid search "
                    f"space; {kind} takes {SEARCH_SPACE_KEYS[kind]}"
                )


def _walk(value: Any, path: tuple[Any, ...]) -> Iterator[tuple[tuple[Any, ...], Any]]:
    """Every node of nested mappings and lists with its path; search spaces are leaves."""
    yield path, value
    if isinstance(value, dict) and not is_search_space(value):
        for key, item in value.items():
            yield from _walk(item, (*path, key))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            yield from _walk(item, (*path, index))


def _format_path(prefix: str, path: tuple[Any, ...]) -> str:
    return prefix + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in path)


def _valid_search_arg(kind: str, arg: Any) -> bool:
    if kind in ("grid_search", "choice"):
        return isinstance(arg, list) and len(arg) > 0
    if not (isinstance(arg, list) and len(arg) == 2):
        return False
    low, high = arg
    if kind == "randint":
        return _is_int(low) and _is_int(high) and low < high
    if not (_is_number(low) and _is_number(high) and low < high):
        return False
    return kind == "uniform" or low > 0


def search_candidates(spec: dict[str, Any]) -> list[Any]:
    """Values that stand for a search space when validating a config.

    All grid and choice values; the end points of numeric ranges (randint's
    high end is exclusive). The first is the representative sample.
    """
    kind, arg = next(iter(spec.items()))
    if kind in ("grid_search", "choice"):
        return list(arg)
    low, high = arg
    return [low, high - 1] if kind == "randint" else [low, high]


def representative(value: Any) -> Any:
    """`value` with every search space replaced by its first candidate."""
    if is_search_space(value):
        return search_candidates(value)[0]
    if isinstance(value, dict):
        return {k: representative(v) for k, v in value.items()}
    if isinstance(value, list):
        return [representative(v) for v in value]
    return value


def config_variants(config: dict[str, Any]) -> Iterator[tuple[str | None, Any, dict[str, Any]]]:
    """Concrete configs covering every candidate of every search space.

    Yields `(path, value, config)`: first the representative config (path and
    value None), then, for each search space in turn, one config per
    candidate with all other search spaces at their representative. Linear
    in the number of candidates, unlike the full grid, and enough to blame a
    single bad value.
    """
    yield None, None, representative(config)
    for path, node in _walk(config, ()):
        if not is_search_space(node):
            continue
        for candidate in search_candidates(node)[1:]:
            variant = copy.deepcopy(config)
            parent = variant
            for part in path[:-1]:
                parent = parent[part]
            parent[path[-1]] = candidate
            yield _format_path("", path)[1:], candidate, representative(variant)


def to_tune_search_space(value: Any) -> Any:
    """`value` with every search-space marker replaced by its Ray Tune object."""
    from ray import tune

    if is_search_space(value):
        kind, arg = next(iter(value.items()))
        if kind in ("grid_search", "choice"):
            return getattr(tune, kind)(list(arg))
        return getattr(tune, kind)(*arg)  # uniform, loguniform, randint: (low, high)
    if isinstance(value, dict):
        return {k: to_tune_search_space(v) for k, v in value.items()}
    if isinstance(value, list):
        return [to_tune_search_space(v) for v in value]
    return value


def searched_keys(param_space: Mapping[str, Any]) -> list[str]:
    """'/'-joined keys of the Tune search spaces inside a (nested) param space.

    Scans the dict Tune will see (`AlgorithmConfig.to_dict()`), so the keys
    are the ones under which `Result.config` holds the sampled values (e.g.
    'lambda', not 'lambda_'). Tune treats any mapping with a 'grid_search'
    key as a grid.
    """
    from ray.tune.search.sample import Domain

    keys = []
    for path, node in _walk(dict(param_space), ()):
        if isinstance(node, Domain) or (isinstance(node, dict) and "grid_search" in node):
            if path and not isinstance(path[-1], int):
                keys.append("/".join(map(str, path)))
    return keys


# --------------------------------------------------------------------------
# Config keys and value types
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ConfigSchema:
    """What `update_from_dict` of one algorithm's config accepts.

    `defaults` maps each accepted attribute to its default value (None: any
    type); `aliases` maps legacy spellings to attributes; `evaluation_keys`
    are the keyword arguments of `AlgorithmConfig.evaluation()`, through which
    `update_from_dict` routes every `evaluation_*` key (an `evaluation_*` key
    missing there is a TypeError, not a silently set attribute); `deprecated`
    maps names RLlib still knows but no longer uses to its deprecation
    message (empty for a bare placeholder attribute).
    """

    algorithm: str
    defaults: Mapping[str, Any]
    aliases: Mapping[str, str] = dataclasses.field(default_factory=dict)
    evaluation_keys: frozenset[str] = frozenset()
    deprecated: Mapping[str, str] = dataclasses.field(default_factory=dict)

    @classmethod
    def for_algorithm(cls, algo_cls: type[Algorithm]) -> ConfigSchema:
        """Reads the schema off a default config of `algo_cls` (imports RLlib).

        `hasattr(config, key)` alone would also accept method names such as
        'training', which `update_from_dict` would then overwrite with a value.
        Accepted are instance attributes, settable properties and the special
        and legacy keys `update_from_dict` handles itself. Deprecated are
        attributes still holding RLlib's DEPRECATED_VALUE placeholder (setting
        one, e.g. the old `sgd_minibatch_size`, is silently ignored) and
        properties whose getter raises RLlib's deprecation error.
        """
        from ray._common.deprecation import DEPRECATED_VALUE

        default = algo_cls.get_default_config()
        defaults: dict[str, Any] = {
            k: v for k, v in vars(default).items() if k not in ("algo_class", "_is_frozen")
        }
        deprecated = {
            k: ""
            for k, v in defaults.items()
            if type(v) is type(DEPRECATED_VALUE) and v == DEPRECATED_VALUE
        }
        # Renamed settings: RLlib's getters raise only the first time in a
        # process (log_once), their setters every time, so ask the setters
        # (on a throwaway config, with the value the getter gave).
        probe = algo_cls.get_default_config()
        for klass in type(default).__mro__:
            for name, attr in vars(klass).items():
                if not isinstance(attr, property) or attr.fset is None or name in defaults:
                    continue
                try:
                    defaults[name] = getattr(default, name)
                except ValueError as err:
                    defaults[name] = None
                    deprecated[name] = _first_line(err)
                    continue
                try:
                    setattr(probe, name, defaults[name])
                except ValueError as err:
                    defaults[name] = None
                    deprecated[name] = _first_line(err)
                except TypeError:
                    pass
        for key in SPECIAL_CONFIG_KEYS:
            defaults[key] = {}
        aliases = {
            old: new
            for old in LEGACY_CONFIG_ALIASES
            if (new := type(default)._translate_special_keys(old, warn_deprecated=False)) != old
        }
        evaluation_keys = frozenset(inspect.signature(type(default).evaluation).parameters) - {
            "self"
        }
        return cls(algo_cls.__name__, defaults, aliases, evaluation_keys, deprecated)

    def canonical(self, key: str) -> str | None:
        """The attribute `key` sets, or None if the algorithm does not know it."""
        name = self.aliases.get(key, key)
        if name.startswith("evaluation_") and self.evaluation_keys:
            return name if name in self.evaluation_keys else None
        return name if name in self.defaults else None

    def suggestions(self, key: str) -> list[str]:
        """Close valid names for an unknown `key`, best first."""
        names = [
            k for k in self.defaults if not k.startswith("_") and k not in self.deprecated
        ] + list(self.aliases)
        return difflib.get_close_matches(key, names, n=3, cutoff=0.6)


def check_config_keys(config: Mapping[str, Any], schema: ConfigSchema, where: str) -> None:
    """Checks config keys against `schema` and values against the defaults' types.

    `evaluation_config` holds config overrides for evaluation and is checked
    the same way. Values inside search spaces are checked candidate by
    candidate.
    """
    for key, value in config.items():
        name = schema.canonical(key) if isinstance(key, str) else None
        if name is None:
            close = schema.suggestions(key) if isinstance(key, str) else []
            hint = f"; did you mean {' or '.join(map(repr, close))}?" if close else ""
            raise ExperimentError(
                f"{where}: unknown config key {key!r} for {schema.algorithm}{hint} "
                f"(valid keys are the attributes of {schema.algorithm}'s AlgorithmConfig)"
            )
        if name in schema.deprecated:
            close = schema.suggestions(key)
            hint = f"; did you mean {' or '.join(map(repr, close))}?" if close else ""
            raise ExperimentError(
                f"{where}: config key {key!r} is deprecated in this RLlib: "
                f"{schema.deprecated[name] or 'its value would be ignored'}{hint}"
            )
        default = schema.defaults.get(name)
        candidates = search_candidates(value) if is_search_space(value) else [value]
        for candidate in candidates:
            problem = _type_problem(candidate, default)
            if problem:
                raise ExperimentError(
                    f"{where}: config key {key!r} has value {candidate!r} "
                    f"({_describe(candidate)}); {problem} (default: {default!r})"
                )
        if name == "evaluation_config" and isinstance(value, dict):
            check_config_keys(value, schema, f"{where}: evaluation_config")


def floats_where_floats(config: Mapping[str, Any], schema: ConfigSchema) -> dict[str, Any]:
    """`config` with integers turned into floats where the default is a float.

    YAML reads `entropy_coeff: -1` as an int, and RLlib's checks are often
    `isinstance(x, float) and ...` (PPO's entropy_coeff >= 0 check is), so an
    int would slip past them. Search-space candidates are converted too.
    """

    def to_float(value: Any) -> Any:
        if is_search_space(value):
            kind, arg = next(iter(value.items()))
            return {kind: [to_float(v) for v in arg] if kind != "randint" else arg}
        return float(value) if _is_int(value) else value

    converted = {}
    for key, value in config.items():
        name = schema.canonical(key)
        default = schema.defaults.get(name) if name else None
        if name == "evaluation_config" and isinstance(value, dict):
            value = floats_where_floats(value, schema)
        elif isinstance(default, float):
            value = to_float(value)
        converted[key] = value
    return converted


def _type_problem(value: Any, default: Any) -> str | None:
    """Why `value` cannot replace `default`, or None if its type is plausible.

    Deliberately loose where RLlib is: numbers accept schedules (lists) and
    'auto', strings accept numbers (rollout_fragment_length: 'auto' or 200);
    a None or non-plain default accepts anything.
    """
    if value is None or default is None:
        return None
    if isinstance(default, bool):
        return None if isinstance(value, bool) else "must be true or false"
    if _is_number(default):
        if _is_number(value) or isinstance(value, list) or value == "auto":
            return None
        return "must be a number"
    if isinstance(default, str):
        return None if isinstance(value, str) or _is_number(value) else "must be a string"
    if isinstance(default, dict):
        return None if isinstance(value, dict) else "must be a mapping"
    if isinstance(default, list | tuple):
        return None if isinstance(value, list) else "must be a list"
    return None


# --------------------------------------------------------------------------
# RLlib-aware resolution
# --------------------------------------------------------------------------


def resolve_algorithm(run: str, where: str) -> type[Algorithm]:
    """The RLlib Algorithm class that Tune's registry knows under `run`."""
    from ray.rllib.algorithms.algorithm import Algorithm
    from ray.rllib.algorithms.registry import ALGORITHMS
    from ray.tune.error import TuneError
    from ray.tune.registry import TRAINABLE_CLASS, get_trainable_cls

    import dve_rllib

    # Registered at import, but a ray.shutdown() in this process since then
    # (tests, notebooks) empties Tune's registry: register again (idempotent).
    dve_rllib.register()
    try:
        algo_cls = get_trainable_cls(run)
    except TuneError:
        known = sorted(set(ALGORITHMS) | _registered_names(TRAINABLE_CLASS))
        known = [k for k in known if not k.startswith("__")]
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

    They look the name up in Tune's registry (`tune.register_env`), else
    hand it to `gymnasium.make_vec`, which also accepts 'module:EnvId' and
    version-less ids.
    """
    import gymnasium
    from gymnasium.envs.registration import find_highest_version, parse_env_id
    from ray.tune.registry import ENV_CREATOR, _global_registry

    if _global_registry.contains(ENV_CREATOR, env):
        return
    module, _, env_id = env.rpartition(":")
    if module:
        try:
            importlib.import_module(module)
        except ImportError as err:
            raise ExperimentError(
                f"{where}: 'env: {env}': cannot import module {module!r} ({err})"
            ) from None
    if env_id in gymnasium.envs.registry:
        return
    try:
        namespace, name, version = parse_env_id(env_id)
    except gymnasium.error.Error:
        pass
    else:
        if version is None and find_highest_version(namespace, name) is not None:
            return
    known = sorted(_registered_names(ENV_CREATOR)) + list(gymnasium.envs.registry)
    close = difflib.get_close_matches(env_id, known, n=3, cutoff=0.6)
    hint = f"; did you mean {' or '.join(map(repr, close))}?" if close else ""
    raise ExperimentError(
        f"{where}: unknown environment 'env: {env}'{hint} It must be registered with "
        "ray.tune.registry.register_env or be a gymnasium id (optionally 'module:EnvId')"
    )


def _registered_names(category: str) -> set[str]:
    """Names registered with Tune before `ray.init` (only used for suggestions)."""
    from ray.tune.registry import _global_registry

    pending = getattr(_global_registry, "_to_flush", {})
    return {key for cat, key in pending if cat == category}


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
        raise ExperimentError(f"config key {key!r}: {_first_line(err)}") from None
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


def prepare_experiment(spec: ExperimentSpec) -> PreparedExperiment:
    """Resolves and validates everything RLlib can check without Ray running.

    Runs the algorithm config's own `validate()` on a representative config
    and on one variant per search-space candidate, so a bad grid value is
    reported now and not after a cluster start.
    """
    where = spec.where
    with _quiet_rllib():
        algo_cls = resolve_algorithm(spec.run, where)
        check_env(spec.env, where)
        schema = ConfigSchema.for_algorithm(algo_cls)
        check_config_keys(spec.config, schema, where)
        config = floats_where_floats(spec.config, schema)
        resources: dict[str, float] = {}
        for path, value, variant in config_variants(config):
            with_value = f" (with {path}={value!r})" if path else ""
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
            f"{where}: unknown scheduler{_suggest(key, SCHEDULER_IMPORT)}; "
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
                f"{where}: unknown argument {unknown[0]!r}{_suggest(unknown[0], accepted)}; "
                f"it takes {', '.join(sorted(accepted)) or 'no arguments'}"
            )
        return scheduler_cls(**kwargs)
    except (ValueError, TypeError, ImportError, AssertionError) as err:  # Tune asserts its args
        if isinstance(err, ExperimentError):
            raise
        raise ExperimentError(f"{where}: {_first_line(err)}") from None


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


def _first_line(err: BaseException) -> str:
    text = str(err).strip() or type(err).__name__
    return text.splitlines()[0]


# --------------------------------------------------------------------------
# Small helpers
# --------------------------------------------------------------------------


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _describe(value: Any) -> str:
    """'a string', 'a list', ...: the YAML/JSON kind of a value, for messages."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, dict):
        return "a mapping"
    return f"a {type(value).__name__}"


def _suggest(key: Any, valid: Mapping[str, Any], renamed: Mapping[str, str] | None = None) -> str:
    if not isinstance(key, str):
        return ""
    if renamed and key in renamed:
        return f" (renamed to {renamed[key]!r})"
    close = difflib.get_close_matches(key, list(valid), n=2, cutoff=0.6)
    return f"; did you mean {' or '.join(map(repr, close))}?" if close else ""
