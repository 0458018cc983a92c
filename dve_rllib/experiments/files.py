"""Experiment files: YAML and JSON, their experiments as `ExperimentSpec`s, and overrides.

Turns a file of experiments (``name: {env, run, stop, config, ...}``, the
format of the `rllib` CLI that Ray 2.60 removed) into validated
`ExperimentSpec`s. Only what can be checked without RLlib is checked here;
the names of algorithms, environments and config keys are checked by
`dve_rllib.experiments.build.prepare_experiment`.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from dve_rllib.experiments.errors import ExperimentError, suggest
from dve_rllib.experiments.schema import check_checkpoint_field, checkpoint_fields
from dve_rllib.experiments.search_spaces import check_search_spaces, is_search_space
from dve_rllib.options import describe, is_int, is_number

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


#: The most nodes a file may hold once its aliases are expanded. Aliases are
#: shared, not copied, when the file is read, but every later walk over the
#: config (checks, search-space expansion, Tune's copies) visits each use: a
#: few lines of nested aliases ("billion laughs") would never finish.
MAX_EXPANDED_NODES = 100_000


def _check_expansion(root: yaml.Node) -> None:
    """ComposerError if `root`, its aliases expanded, exceeds `MAX_EXPANDED_NODES`."""
    sizes: dict[int, int] = {}
    open_nodes: set[int] = set()

    def size(node: yaml.Node) -> int:
        key = id(node)
        if key in sizes:
            return sizes[key]
        if key in open_nodes:
            raise yaml.composer.ComposerError(
                None, None, "found an alias that contains itself", node.start_mark
            )
        open_nodes.add(key)
        total = 1
        if isinstance(node, yaml.SequenceNode):
            total += sum(size(child) for child in node.value)
        elif isinstance(node, yaml.MappingNode):
            total += sum(size(k) + size(v) for k, v in node.value)
        open_nodes.discard(key)
        if total > MAX_EXPANDED_NODES:
            raise yaml.composer.ComposerError(
                None,
                None,
                f"aliases expand to more than {MAX_EXPANDED_NODES} values (at most "
                f"{MAX_EXPANDED_NODES} allowed; nested aliases, a 'billion laughs' file?)",
                node.start_mark,
            )
        sizes[key] = total
        return total

    size(root)


def _get_single_node(loader: _Loader) -> yaml.Node | None:
    node = yaml.SafeLoader.get_single_node(loader)
    if node is not None:
        _check_expansion(node)
    return node


_Loader.get_single_node = _get_single_node  # type: ignore[method-assign]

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
        raise ExperimentError(f"{path}: malformed YAML: {_yaml_problem(err)}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ExperimentError(f"{path}: cannot read: {err}") from None


def _yaml_problem(err: yaml.YAMLError) -> str:
    """PyYAML's error on one line: what, where ('line 3, column 6'), and in what context.

    Its own text spans several lines, each repeating the file name.
    """
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None)
    if mark is None or problem is None:
        return " ".join(str(err).split())
    context = getattr(err, "context", None)
    where = f"line {mark.line + 1}, column {mark.column + 1}"
    return f"{problem} at {where}" + (f" ({context})" if context else "")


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
        raise ExperimentError(f"{option}: expected a JSON object, got {describe(value)} {text!r}")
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
        got = "an empty file" if data is None else describe(data)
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
                f"{source}: experiment names must be strings, got {describe(name)} {name!r}"
            )
        check_experiment_name(name, source)
        specs.append(_parse_experiment(name, body, source))
    return specs


def check_experiment_name(name: str, source: str) -> None:
    """Refuses an experiment name that is not one plain directory name.

    Tune writes an experiment to STORAGE/NAME: a name with a path separator,
    '..' or an absolute path would put results (and overwrite files) outside
    the storage path.
    """
    bad = (
        not name.strip()
        or name in (".", "..")
        or any(sep in name for sep in ("/", "\\", os.sep))
        or any(ord(c) < 32 for c in name)
        or name.startswith("~")
    )
    if bad:
        raise ExperimentError(
            f"{source}: experiment name {name!r}: must be one directory name under the storage "
            "path: not empty, '.' or '..', without '/', '\\' or control characters, not "
            "starting with '~' (Tune writes STORAGE/NAME)"
        )


def _parse_experiment(name: str, body: Any, source: str) -> ExperimentSpec:
    where = f"{source}: experiment '{name}'"
    if not isinstance(body, dict):
        raise ExperimentError(
            f"{where}: must be a mapping with keys such as env, run, stop and config, "
            f"got {describe(body)} {body!r}"
        )
    for key in body:
        if key not in EXPERIMENT_KEYS:
            raise ExperimentError(
                f"{where}: unknown key {key!r}{suggest(key, EXPERIMENT_KEYS, RENAMED_EXPERIMENT_KEYS)}; "
                f"allowed keys: {', '.join(EXPERIMENT_KEYS)}"
            )

    config = body.get("config") or {}
    if not isinstance(config, dict):
        raise ExperimentError(
            f"{where}: 'config' must be {EXPERIMENT_KEYS['config']}, "
            f"got {describe(config)} {config!r}"
        )
    env = body.get("env")
    if env is None:
        env = config.get("env")
    elif "env" in config and config["env"] != env:
        raise ExperimentError(
            f"{where}: 'env' is {env!r} but 'config.env' is {config['env']!r}; give it once"
        )
    if not isinstance(env, str) or not env:
        problem = "has no 'env'" if env is None else f"'env' is {describe(env)} {env!r}"
        raise ExperimentError(f"{where}: {problem}; 'env' must be {EXPERIMENT_KEYS['env']}")
    config = {k: v for k, v in config.items() if k != "env"}

    run = body.get("run")
    if not isinstance(run, str) or not run:
        problem = "has no 'run'" if run is None else f"'run' is {describe(run)} {run!r}"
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
            f"{where}: must be {EXPERIMENT_KEYS['stop']}, got {describe(stop)} {stop!r}"
        )
    for key, value in stop.items():
        if not isinstance(key, str):
            raise ExperimentError(f"{where}: keys must be result names, got {key!r}")
        if isinstance(value, dict):
            raise ExperimentError(
                f"{where}: {key!r} is a mapping; Tune wants flat keys, write nested result "
                f"keys with '/', e.g. '{key}/{next(iter(value), 'name')}'"
            )
        if not is_number(value):
            raise ExperimentError(
                f"{where}: {key!r} is {describe(value)} {value!r}; stop values must be numbers"
            )
        if not math.isfinite(value):
            # Tune stops when result >= value: never for inf, and no comparison with NaN holds.
            raise ExperimentError(
                f"{where}: {key!r} is {value!r}; stop values must be finite numbers "
                "(this one could never be reached, and the trial would run forever)"
            )
        minimum = STOP_COUNTER_MINIMUMS.get(key)
        if minimum is not None and value < minimum:
            raise ExperimentError(
                f"{where}: {key!r} is {value!r}; must be >= {minimum:g} ({key} counts up "
                "from the first result, so this stops the trial before it trains)"
            )
    return dict(stop)


#: Counters of a trial's results that grow from their first value on: a stop
#: value below the first one the trial reports means "stop at once".
STOP_COUNTER_MINIMUMS: dict[str, float] = {
    "training_iteration": 1,
    "time_total_s": 0,
    "timesteps_total": 1,
    "num_env_steps_sampled_lifetime": 1,
    "num_env_steps_trained_lifetime": 1,
    "num_agent_steps_sampled_lifetime": 1,
    "env_runners/num_env_steps_sampled_lifetime": 1,
    "env_runners/num_episodes_lifetime": 1,
}


def _checkpoint_kwargs(body: Mapping[str, Any], where: str) -> dict[str, Any]:
    given = body.get("checkpoint_config") or {}
    if not isinstance(given, dict):
        raise ExperimentError(
            f"{where}: 'checkpoint_config' must be {EXPERIMENT_KEYS['checkpoint_config']}, "
            f"got {describe(given)} {given!r}"
        )
    fields = checkpoint_fields()
    kwargs = {}
    for key, value in given.items():
        if key not in fields:
            raise ExperimentError(
                f"{where}: unknown checkpoint_config key {key!r}{suggest(key, fields)}; "
                f"allowed keys: {', '.join(fields)}"
            )
        kwargs[key] = check_checkpoint_field(key, value, f"{where}: 'checkpoint_config.{key}'")
    for legacy, field in LEGACY_CHECKPOINT_KEYS.items():
        if legacy not in body:
            continue
        if field in kwargs:
            raise ExperimentError(
                f"{where}: both '{legacy}' and 'checkpoint_config.{field}' are set; give one"
            )
        kwargs[field] = check_checkpoint_field(field, body[legacy], f"{where}: '{legacy}'")
    return kwargs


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
        f"{where}: 'scheduler' is {describe(value)} {value!r}; must be {EXPERIMENT_KEYS['scheduler']}"
    )


def _int_key(body: dict[str, Any], key: str, where: str, *, default: int, minimum: int) -> int:
    value = body.get(key, default)
    if not is_int(value) or value < minimum:
        raise ExperimentError(
            f"{where}: '{key}' is {describe(value)} {value!r}; must be {EXPERIMENT_KEYS[key]}"
        )
    return value


def _optional_str(body: dict[str, Any], key: str, where: str) -> str | None:
    value = body.get(key)
    if value is not None and (not isinstance(value, str) or not value):
        raise ExperimentError(
            f"{where}: '{key}' is {describe(value)} {value!r}; must be {EXPERIMENT_KEYS[key]}"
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
    experiment_keys: Mapping[str, Any] | None = None,
) -> ExperimentSpec:
    """Applies --stop (replaces), --config (deep-merged), --storage-path and the
    `experiment_keys` of the command line (checkpoint_freq, checkpoint_at_end,
    keep_checkpoints_num, num_samples: checked like the file's, and replacing
    the file's values, in checkpoint_config too).
    """
    changes: dict[str, Any] = {}
    keys = dict(experiment_keys or {})
    if "num_samples" in keys:
        changes["num_samples"] = _int_key(keys, "num_samples", "command line", default=1, minimum=1)
    checkpoint = dict(spec.checkpoint)
    for legacy, field in LEGACY_CHECKPOINT_KEYS.items():
        if legacy in keys:
            checkpoint[field] = check_checkpoint_field(
                field, keys[legacy], f"command line: '{legacy}'"
            )
    if checkpoint != spec.checkpoint:
        changes["checkpoint"] = checkpoint
    if stop is not None:
        changes["stop"] = validate_stop(dict(stop), "--stop")
    if config is not None:
        config = dict(config)
        if "env" in config:
            env = config.pop("env")
            if not isinstance(env, str) or not env:
                raise ExperimentError(
                    f"--config: 'env' is {describe(env)} {env!r}; must be {EXPERIMENT_KEYS['env']}"
                )
            changes["env"] = env
        merged = deep_merge(spec.config, config)
        check_search_spaces(merged, f"{spec.where}: config (with --config)")
        changes["config"] = merged
    if storage_path is not None:
        changes["storage_path"] = storage_path
    return dataclasses.replace(spec, **changes)


#: URI schemes of the pyarrow filesystems Tune can write results to (they need
#: the service's credentials; Tune reports what fails). Other schemes, e.g.
#: http://, would fail after Ray started with a pyarrow traceback.
REMOTE_STORAGE_SCHEMES = ("s3", "gs", "gcs", "hdfs", "viewfs", "abfs", "abfss")

#: Mount points of kernel and device filesystems (/dev/shm, a tmpfs, is fine).
SPECIAL_FILESYSTEMS = ("/proc", "/sys", "/dev")


def resolve_storage_path(path: str | None) -> str:
    """Makes a storage path absolute (relative to the working directory).

    URIs such as s3://bucket/dir are left alone; Tune reads those itself. An
    existing non-directory is refused before anything starts.
    """
    path = path or DEFAULT_STORAGE_PATH
    if "\0" in path:
        raise ExperimentError(f"storage path {path!r}: contains a NUL character")
    scheme = re.match(r"^([A-Za-z][A-Za-z0-9+.-]*)://", path)
    if scheme and scheme.group(1).lower() == "file":
        path = path[len("file://") :] or "/"
    elif scheme:
        name = scheme.group(1).lower()
        if name not in REMOTE_STORAGE_SCHEMES:
            raise ExperimentError(
                f"storage path {path!r}: unsupported URI scheme {name + '://'!r}; give a local "
                f"directory, file://DIR or {', '.join(s + '://' for s in REMOTE_STORAGE_SCHEMES)} "
                "(pyarrow filesystems Tune writes to)"
            )
        return path
    resolved = os.path.abspath(os.path.expanduser(path))
    special = next(
        (
            root
            for root in SPECIAL_FILESYSTEMS
            if resolved == root or resolved.startswith(root + os.sep)
        ),
        None,
    )
    if special is not None and not resolved.startswith("/dev/shm"):
        raise ExperimentError(
            f"storage path {resolved}: {special} is a special filesystem (kernel or device "
            "files), not a place for results; give a directory on a disk"
        )
    if os.path.exists(resolved) and not os.path.isdir(resolved):
        raise ExperimentError(f"storage path {resolved}: exists and is not a directory")
    # Tune creates the directory only once the trials start, after Ray did:
    # a path it cannot create would end in a traceback. The nearest existing
    # ancestor decides whether it can be created.
    ancestor = os.path.dirname(resolved)
    while not os.path.exists(ancestor):
        ancestor = os.path.dirname(ancestor)
    if not os.path.exists(resolved) and not os.path.isdir(ancestor):
        raise ExperimentError(
            f"storage path {resolved}: cannot be created, {ancestor} is a file, not a "
            "directory; give a directory path"
        )
    writable = resolved if os.path.exists(resolved) else ancestor
    if not os.access(writable, os.W_OK | os.X_OK):
        raise ExperimentError(
            f"storage path {resolved}: {writable} is not writable; give a directory you can write"
        )
    return resolved
