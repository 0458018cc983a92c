"""The env_config of the project's envs, checked in the driver before Ray starts.

An env checks its config when an env runner builds it, inside a trial, after
Ray started and behind remote tracebacks. `check_env_config` runs the same
checks (the envs' own: `check_procgen_config`, `resolve_testbed_config`,
`NavigationConfig`) on each concrete config of an experiment. `absolute_env_paths`
makes the relative paths of an env_config absolute against the directory the
user ran `rllib` in: a trial runs in its own working directory, where a
relative data_dir would be looked for (and reported) otherwise.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

from dve_rllib.experiments.errors import ExperimentError
from dve_rllib.experiments.files import deep_merge
from dve_rllib.experiments.search_spaces import is_search_space
from dve_rllib.navigation.config import DEFAULT_CONFIG as DEFAULT_NAVIGATION_CONFIG
from dve_rllib.navigation.config import NavigationConfig
from dve_rllib.procgen.env import check_procgen_config
from dve_rllib.testbed.env import resolve_testbed_config

#: Env name -> the env_config keys that are paths (made absolute in the driver).
PATH_KEYS: dict[str, tuple[str, ...]] = {
    "procgen": ("resource_root",),
    "navigation": ("data_dir", "glove_path", "episodes_dir", "cache_dir"),
}


def absolute_env_paths(env: str, config: Mapping[str, Any], cwd: str | None = None) -> dict:
    """`config` (an experiment's config) with its env_configs' relative paths made absolute.

    Relative to `cwd` (default: the working directory). The navigation env's
    SAVN data_dir defaults to the relative data/thor_offline_data, so it is
    filled in for the savn_offline backend too. Candidates of search spaces
    are converted one by one; `evaluation_config.env_config` as well.
    """
    cwd = cwd or os.getcwd()
    keys = PATH_KEYS.get(env, ())
    if not keys:
        return dict(config)

    def absolute(value: Any) -> Any:
        if isinstance(value, str) and value:
            return os.path.join(cwd, os.path.expanduser(value))
        if is_search_space(value):
            kind, arg = next(iter(value.items()))
            if kind in ("grid_search", "choice") and isinstance(arg, list):
                return {kind: [absolute(v) for v in arg]}
        return value

    def convert(env_config: Any) -> Any:
        if not isinstance(env_config, dict):
            return env_config
        converted = {k: absolute(v) if k in keys else v for k, v in env_config.items()}
        if env == "navigation" and converted.get("backend") == "savn_offline":
            converted.setdefault("data_dir", absolute(DEFAULT_NAVIGATION_CONFIG["data_dir"]))
        return converted

    result = dict(config)
    if "env_config" in result:
        result["env_config"] = convert(result["env_config"])
    evaluation = result.get("evaluation_config")
    if isinstance(evaluation, dict) and "env_config" in evaluation:
        result["evaluation_config"] = {
            **evaluation,
            "env_config": convert(evaluation["env_config"]),
        }
    return result


def check_env_config(env: str, config: Mapping[str, Any], where: str) -> None:
    """ExperimentError naming the key, value and what is allowed, for a bad env_config.

    `config` is one concrete (search spaces resolved) experiment config; its
    `env_config` and, where set, `evaluation_config.env_config` merged over
    it (as RLlib's ``AlgorithmConfig.environment`` deep-merges it, so an
    evaluation env_config may name only what differs, e.g. the split) are
    checked. Envs other than the project's are left to themselves.
    """
    checks = {
        "procgen": check_procgen_config,
        "dve_testbed": resolve_testbed_config,
        "navigation": _navigation,
    }
    if env not in checks:
        return
    configs = [("env_config", config.get("env_config"))]
    evaluation = config.get("evaluation_config")
    if isinstance(evaluation, dict) and "env_config" in evaluation:
        merged = evaluation["env_config"]
        if isinstance(merged, Mapping) and isinstance(config.get("env_config"), Mapping):
            merged = deep_merge(config["env_config"], merged)
        configs.append(("evaluation_config.env_config", merged))
    for key, env_config in configs:
        env_config = {} if env_config is None else env_config
        if not isinstance(env_config, Mapping):
            continue  # the config's type check reports it
        try:
            checks[env](env_config)
        except (ValueError, TypeError, FileNotFoundError) as err:
            text = " ".join(str(err).split())
            raise ExperimentError(f"{where}: config key {key!r} of env {env!r}: {text}") from None


def _navigation(env_config: Mapping[str, Any]) -> None:
    NavigationConfig.from_env_config(env_config).check_paths()
