"""What an experiment's config and checkpoint keys may be: names, types and minimums.

`ConfigSchema` reads an algorithm's config keys off its `update_from_dict`
(which sets any unknown key as a new attribute, so `lrr: 0.1` would pass);
`check_config_keys` checks a config against it, `check_minimums` the sizes and
counts RLlib's `validate()` lets through, `check_checkpoint_field` the fields
of `tune.CheckpointConfig` (Tune checks their ranges, not their types).
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import inspect
import math
import typing
from collections.abc import Callable, Iterable, Mapping
from typing import TYPE_CHECKING, Any

from dve_rllib import rllib_private
from dve_rllib.experiments.errors import ExperimentError, first_line
from dve_rllib.experiments.search_spaces import is_search_space, search_candidates
from dve_rllib.options import describe, is_int, is_number

# Ray and RLlib are imported inside the functions: the `rllib` parser imports
# this module and stays Ray-free.
if TYPE_CHECKING:
    from ray.rllib.algorithms.algorithm import Algorithm


#: Config keys `update_from_dict` handles itself rather than by `setattr`.
#: `model_config` is a read-only property there, so it goes through
#: `AlgorithmConfig.rl_module(model_config=...)` instead (see
#: `build_algorithm_config`).
SPECIAL_CONFIG_KEYS = ("multiagent", "model_config")


#: The message of a config key whose value RLlib would silently ignore.
RETIRED = "is deprecated in this RLlib: its value would be ignored"


@functools.cache
def checkpoint_fields() -> dict[str, tuple[type, ...]]:
    """The public fields of `tune.CheckpointConfig` -> the types they take (None: NoneType)."""
    from ray.tune import CheckpointConfig

    hints = typing.get_type_hints(CheckpointConfig)
    return {
        field.name: typing.get_args(hints[field.name]) or (hints[field.name],)
        for field in dataclasses.fields(CheckpointConfig)
        if not field.name.startswith("_")
    }


def check_checkpoint_field(field: str, value: Any, where: str) -> Any:
    """Checks one `tune.CheckpointConfig` field: its annotated type, then Tune's own checks.

    Tune checks ranges and choices (`num_to_keep` >= 1, `checkpoint_score_order`
    max or min) but not types: `checkpoint_at_end: "yes"` would pass as true.
    """
    from ray.tune import CheckpointConfig

    types = checkpoint_fields()[field]
    if not any(_has_type(value, t) for t in types):
        allowed = " or ".join(_TYPE_WORDS.get(t, t.__name__) for t in types)
        raise ExperimentError(f"{where} is {describe(value)} {value!r}; must be {allowed}")
    try:
        CheckpointConfig(**{field: value})
    except (ValueError, TypeError) as err:
        raise ExperimentError(
            f"{where} is {describe(value)} {value!r}; {first_line(err)}"
        ) from None
    return value


_TYPE_WORDS = {bool: "true or false", int: "an integer", str: "a string", type(None): "null"}


def _has_type(value: Any, expected: type) -> bool:
    if expected is int:
        return is_int(value)
    if expected is type(None):
        return value is None
    return isinstance(value, expected)


# --------------------------------------------------------------------------
# Config keys and value types
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Setting:
    """What `AlgorithmConfig.update_from_dict` does with one config key.

    `attribute` is the attribute it sets (None: the key is unknown);
    `default` that attribute's default (None: any type); `problem` says why
    the key cannot be used (e.g. `RETIRED`), None if it can.
    """

    attribute: str | None
    default: Any = None
    problem: str | None = None


UNKNOWN = Setting(None)


class ConfigSchema:
    """The config keys of one algorithm, read off its `update_from_dict`.

    `update_from_dict` sets any key it does not handle itself as an
    attribute, so `lrr: 0.1` becomes a new attribute nothing reads.
    `setting(key)` asks `update_from_dict` itself, on a throwaway default
    config: a key is unknown if it creates an attribute the config did not
    have. `names` are the spellings offered as suggestions.
    """

    def __init__(self, algorithm: str, lookup: Callable[[str], Setting], names: Iterable[str]):
        self.algorithm = algorithm
        self.setting = functools.cache(lookup)
        self.names = tuple(names)

    @classmethod
    def from_table(cls, algorithm: str, table: Mapping[str, Setting]) -> ConfigSchema:
        """A schema with the given settings (every other key unknown)."""
        names = [k for k, s in table.items() if s.problem is None and not k.startswith("_")]
        return cls(algorithm, lambda key: table.get(key, UNKNOWN), names)

    @classmethod
    def for_algorithm(cls, algo_cls: type[Algorithm]) -> ConfigSchema:
        """The schema of `algo_cls`'s config (imports RLlib).

        The keys of `to_dict()`, the classic config dict, are the documented
        spellings. `evaluation_*` keys all go to `evaluation()`, which takes
        only its parameters. RLlib marks retired settings with a placeholder
        default (setting PPO's old `sgd_minibatch_size` is silently ignored).
        """
        default = algo_cls.get_default_config()
        documented = default.to_dict()
        evaluation_keys = set(inspect.signature(type(default).evaluation).parameters) - {"self"}
        marker = object()

        def lookup(key: str) -> Setting:
            if key in SPECIAL_CONFIG_KEYS:
                return Setting(key, {})
            if key.startswith("evaluation_"):
                return Setting(key, documented.get(key)) if key in evaluation_keys else UNKNOWN
            probe = algo_cls.get_default_config()
            before = set(vars(probe))
            try:
                probe.update_from_dict({key: marker})
            except Exception as err:  # noqa: BLE001 (RLlib's setters raise all sorts)
                if key in documented:  # a setter that checks its value (env_config, callbacks)
                    return Setting(key, documented[key])
                return Setting(key, problem=f"cannot be set: {first_line(err)}")
            if set(vars(probe)) - before:
                return UNKNOWN
            hits = [name for name, value in vars(probe).items() if value is marker]
            is_property = isinstance(inspect.getattr_static(probe, key, None), property)
            attribute = key if is_property or key in hits or not hits else hits[0]
            try:
                value = documented[key] if key in documented else getattr(default, attribute)
            except Exception:  # noqa: BLE001 (a getter RLlib deprecated)
                value = None
            if _is_retired(value):
                return Setting(attribute, problem=RETIRED)
            return Setting(attribute, value)

        names = [k for k, v in documented.items() if not k.startswith("_") and not _is_retired(v)]
        # Settings stored as `_name` behind a public property (model_config, ...).
        names += [
            k[1:]
            for k in documented
            if k.startswith("_")
            and isinstance(inspect.getattr_static(default, k[1:], None), property)
        ]
        return cls(algo_cls.__name__, lookup, names)

    def canonical(self, key: str) -> str | None:
        """The attribute `key` sets, or None if the algorithm does not know it."""
        return self.setting(key).attribute

    def suggestions(self, key: str) -> list[str]:
        """Close valid names for an unknown `key`, best first."""
        return difflib.get_close_matches(key, self.names, n=3, cutoff=0.6)


def _is_retired(value: Any) -> bool:
    """Whether a config default is RLlib's placeholder for a retired setting.

    RLlib has no public name for it: its configs import DEPRECATED_VALUE (-1)
    from the private `ray._common.deprecation` (read through
    `dve_rllib.rllib_private`, whose test fails if it moves).
    """
    marker = rllib_private.deprecated_value()
    return type(value) is type(marker) and value == marker


def check_config_keys(config: Mapping[str, Any], schema: ConfigSchema, where: str) -> None:
    """Checks config keys against `schema` and values against the defaults' types.

    `evaluation_config` holds config overrides for evaluation and is checked
    the same way. Values inside search spaces are checked candidate by
    candidate.
    """
    for key, value in config.items():
        setting = schema.setting(key) if isinstance(key, str) else UNKNOWN
        close = schema.suggestions(key) if isinstance(key, str) else []
        hint = f"; did you mean {' or '.join(map(repr, close))}?" if close else ""
        if setting.attribute is None:
            raise ExperimentError(
                f"{where}: unknown config key {key!r} for {schema.algorithm}{hint} "
                f"(valid keys are the attributes of {schema.algorithm}'s AlgorithmConfig)"
            )
        if setting.problem is not None:
            raise ExperimentError(f"{where}: config key {key!r} {setting.problem}{hint}")
        candidates = search_candidates(value) if is_search_space(value) else [value]
        for candidate in candidates:
            problem = _type_problem(candidate, setting.default)
            if problem:
                raise ExperimentError(
                    f"{where}: config key {key!r} has value {candidate!r} "
                    f"({describe(candidate)}); {problem} (default: {setting.default!r})"
                )
        if key == "evaluation_config" and isinstance(value, dict):
            check_config_keys(value, schema, f"{where}: evaluation_config")


#: Sizes and counts that RLlib's `validate()` lets through although a trial
#: cannot run with them (num_epochs: 0 fails inside the learner, a zero batch
#: trains on nothing, -1 env runners fails building the actor): key -> minimum.
#: 'auto' and schedules (lists) are left to RLlib. (PPO's entropy_coeff >= 0
#: RLlib checks itself; `RANGES` has the rest.)
MINIMUM_VALUES: dict[str, int] = {
    "train_batch_size_per_learner": 1,
    "train_batch_size": 1,
    "minibatch_size": 1,
    "num_epochs": 1,
    "rollout_fragment_length": 1,
    "num_envs_per_env_runner": 1,
    "evaluation_duration": 1,
    "num_env_runners": 0,
    "num_learners": 0,
    "evaluation_num_env_runners": 0,
    "num_cpus_per_env_runner": 0,
    "num_gpus_per_env_runner": 0,
    "num_cpus_per_learner": 0,
    "num_gpus_per_learner": 0,
}


#: The most of a count or size that any machine (or cluster) could honour. Far
#: larger values are typos, and would hang the driver before any check of the
#: cluster: the resource request builds one placement bundle per env runner.
MAXIMUM_COUNT = 100_000
MAXIMUM_BATCH = 2**31 - 1

#: Counts and sizes that must be whole numbers: key -> the most allowed.
INTEGER_VALUES: dict[str, int] = {
    "train_batch_size_per_learner": MAXIMUM_BATCH,
    "train_batch_size": MAXIMUM_BATCH,
    "minibatch_size": MAXIMUM_BATCH,
    "num_epochs": MAXIMUM_COUNT,
    "rollout_fragment_length": MAXIMUM_BATCH,
    "num_envs_per_env_runner": MAXIMUM_COUNT,
    "evaluation_duration": MAXIMUM_BATCH,
    "num_env_runners": MAXIMUM_COUNT,
    "num_learners": MAXIMUM_COUNT,
    "evaluation_num_env_runners": MAXIMUM_COUNT,
    "evaluation_interval": MAXIMUM_BATCH,
    "num_aggregator_actors_per_learner": MAXIMUM_COUNT,
}

#: Resources per actor: fractions are fine, but not more than a machine has.
RESOURCE_VALUES = (
    "num_cpus_per_env_runner",
    "num_gpus_per_env_runner",
    "num_cpus_per_learner",
    "num_gpus_per_learner",
    "num_cpus_for_main_process",
)

#: Numbers RLlib's `validate()` lets through although training with them is
#: meaningless or diverges: key -> (is the value allowed, what is allowed).
RANGES: dict[str, tuple[Callable[[float], bool], str]] = {
    "lr": (lambda x: x > 0, "a finite number > 0"),
    "gamma": (lambda x: 0 < x <= 1, "a number in (0, 1]"),
    "lambda_": (lambda x: 0 <= x <= 1, "a number in [0, 1]"),
    "lambda": (lambda x: 0 <= x <= 1, "a number in [0, 1]"),
    "clip_param": (lambda x: x > 0, "a finite number > 0"),
    "vf_clip_param": (lambda x: x > 0, "a number > 0 (inf: no clipping)"),
    "grad_clip": (lambda x: x > 0, "a number > 0 or null (no clipping)"),
    "vf_loss_coeff": (lambda x: x >= 0, "a finite number >= 0"),
    "kl_coeff": (lambda x: x >= 0, "a finite number >= 0"),
    "kl_target": (lambda x: x > 0, "a finite number > 0"),
    "min_time_s_per_iteration": (lambda x: x >= 0, "a finite number >= 0 or null"),
    "min_sample_timesteps_per_iteration": (lambda x: x >= 0, "a finite number >= 0"),
    "min_train_timesteps_per_iteration": (lambda x: x >= 0, "a finite number >= 0"),
    "evaluation_duration": (lambda x: x >= 1, "an integer >= 1 or 'auto'"),
    "evaluation_interval": (lambda x: x >= 0, "an integer >= 0 or null (no evaluation)"),
    "vtrace_clip_rho_threshold": (lambda x: x > 0, "a finite number > 0"),
    "vtrace_clip_pg_rho_threshold": (lambda x: x > 0, "a finite number > 0"),
}

#: Keys whose value may be infinite: it means "no clipping".
INFINITE_ALLOWED = frozenset({"vf_clip_param", "grad_clip"})


def check_minimums(config: Mapping[str, Any], where: str) -> None:
    """ExperimentError for a number of the config that no trial can run with.

    Checks, candidate by candidate inside search spaces: the sizes and counts
    of `MINIMUM_VALUES` (at least their minimum), `INTEGER_VALUES` (whole and
    at most their bound), `RESOURCE_VALUES` (at most `MAXIMUM_COUNT`), the
    `RANGES`, and that no number is NaN or infinite (but `INFINITE_ALLOWED`).
    Schedules (lists) and 'auto' are left to RLlib.
    """
    for key, value in config.items():
        if key == "evaluation_config" and isinstance(value, dict):
            check_minimums(value, f"{where}: evaluation_config")
        for candidate in search_candidates(value) if is_search_space(value) else [value]:
            if not is_number(candidate):
                continue
            problem = _number_problem(key, candidate)
            if problem:
                raise ExperimentError(
                    f"{where}: config key {key!r} has value {candidate!r}; must be {problem}"
                )


def _number_problem(key: Any, value: float) -> str | None:
    """What `value` must be instead, for config key `key`, or None if it can be used."""
    minimum = MINIMUM_VALUES.get(key)
    if minimum is not None and value < minimum:
        return f">= {minimum}"
    if math.isnan(value):
        return RANGES[key][1] if key in RANGES else "a number, not NaN"
    if math.isinf(value) and key not in INFINITE_ALLOWED:
        return RANGES[key][1] if key in RANGES else "a finite number"
    if key in INTEGER_VALUES:
        low = max(minimum or 0, 0)
        bound = INTEGER_VALUES[key]
        if not float(value).is_integer():
            return f"an integer >= {low} (not a fraction)"
        if value > bound:
            return f"an integer in [{low}, {bound}] (no machine honours more)"
    if key in RESOURCE_VALUES and value > MAXIMUM_COUNT:
        return f"a number in [0, {MAXIMUM_COUNT}] (no machine has more)"
    if key in RANGES and not RANGES[key][0](value):
        return RANGES[key][1]
    return None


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
        return float(value) if is_int(value) else value

    converted = {}
    for key, value in config.items():
        if key == "evaluation_config" and isinstance(value, dict):
            value = floats_where_floats(value, schema)
        elif isinstance(schema.setting(key).default, float):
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
    if is_number(default):
        if is_number(value) or isinstance(value, list) or value == "auto":
            return None
        return "must be a number"
    if isinstance(default, str):
        return None if isinstance(value, str) or is_number(value) else "must be a string"
    if isinstance(default, dict):
        return None if isinstance(value, dict) else "must be a mapping"
    if isinstance(default, list | tuple):
        return None if isinstance(value, list) else "must be a list"
    return None
