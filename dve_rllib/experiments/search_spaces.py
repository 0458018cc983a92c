"""Search spaces in an experiment's config: `{grid_search: [..]}`, `{uniform: [lo, hi]}`, ...

The markers are checked here (Tune would accept `{grid_search: []}` and fail
later), stand-in values are chosen for validating a config before Ray starts,
and the markers become Ray Tune search-space objects.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator, Mapping
from typing import Any

from dve_rllib.experiments.errors import ExperimentError
from dve_rllib.options import is_int, is_number

# Ray is imported inside the functions: the `rllib` parser imports this module
# and stays Ray-free.

#: Search-space markers inside `config` -> what their argument must be.
SEARCH_SPACE_KEYS: dict[str, str] = {
    "grid_search": "a non-empty list of values",
    "choice": "a non-empty list of values",
    "uniform": "[low, high] numbers with low < high",
    "loguniform": "[low, high] numbers with 0 < low < high",
    "randint": "[low, high] integers with low < high (high is exclusive)",
}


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


def grid_sizes(value: Any) -> list[int]:
    """The length of each `grid_search` inside `value`: Tune runs their product of trials."""
    return [
        len(node["grid_search"])
        for _, node in _walk(value, ())
        if is_search_space(node) and "grid_search" in node and isinstance(node["grid_search"], list)
    ]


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
        return is_int(low) and is_int(high) and low < high
    if not (is_number(low) and is_number(high) and low < high):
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
