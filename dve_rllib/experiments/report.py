"""The end of a run: what each experiment's trials gave, why a trial failed, what to do next.

`report` prints the summary of `rllib train` (the final training and
evaluation episode returns, lengths and navigation efficiency, searched
values, logs, checkpoint and the next commands); `root_cause` finds the
error behind a trial failure that Ray wrapped in its own.
"""

from __future__ import annotations

import math
import numbers
import os
import re
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from dve_rllib.algorithms.env_probe import env_creation_error
from dve_rllib.experiments.build import PreparedExperiment
from dve_rllib.experiments.console import print_error
from dve_rllib.experiments.files import ExperimentSpec

# Ray (and the algorithm modules built on it) are imported inside the
# functions: the `rllib` parser imports this module and stays Ray-free.
if TYPE_CHECKING:
    from ray.tune import Result, ResultGrid

#: Up to this many trials the summary shows each; beyond, the best one.
SUMMARY_MAX_TRIALS = 4


#: (label, result key prefix, navigation-efficiency key) of the episode metrics.
EPISODE_GROUPS = (
    ("training", "env_runners", "dve/train_navigation_efficiency_x1e-2"),
    ("evaluation", "evaluation/env_runners", "dve/evaluation_navigation_efficiency_x1e-2"),
)


def report(item: PreparedExperiment, results: ResultGrid, watch: Any) -> bool:
    """Prints what the experiment gave and what to do next; returns whether a trial failed."""
    spec = item.spec
    failed = [r for r in results if r.error is not None]
    experiment_path = results.experiment_path
    print(
        f"\n== {spec.name}: {len(results)} trial(s), {len(failed)} failed; "
        f"results in {experiment_path}"
    )
    done = [r for r in results if r.error is None]
    ranked = _ranked(done, item.metric, item.mode)
    if len(results) > 1 and not ranked:
        print(f"no trial reported {item.metric!r}, so there is no best trial")
    if len(done) > SUMMARY_MAX_TRIALS:
        shown = ranked[:1] or done[:1]
    else:
        shown = ranked + [r for r in done if all(r is not x for x in ranked)]
    for result in shown:
        name = os.path.basename(result.path)
        if len(results) > 1 and ranked and result is ranked[0]:
            print(f"best trial ({item.metric}, {item.mode}): {name}")
        else:
            print(f"trial {name}")
        # A trial that ended before a --resume reports nothing now: its last result
        # (all that Tune kept of it) stands in.
        episodes = watch.episodes.get(result.path) or _episodes_of(result.metrics or {})
        for line in trial_summary(result, item, episodes):
            print(f"  {line}")
    if len(done) > len(shown):
        print(f"({len(done) - len(shown)} more finished trials: see TensorBoard)")
    for result in failed:
        _print_failure(spec, result, watch.failed_configs.get(result.path, {}))
    _print_next_steps(experiment_path, shown)
    return bool(failed)


def _episodes_of(metrics: dict) -> dict[str, dict]:
    """The episode groups (training, evaluation) that one result has episodes of."""
    return {
        group: metrics
        for group, prefix, _ in EPISODE_GROUPS
        if finite(lookup(metrics, f"{prefix}/episode_return_mean"))
    }


def trial_summary(result: Result, item: PreparedExperiment, episodes: dict[str, dict]) -> list[str]:
    """The lines about one finished trial: searched values, episodes, logs, checkpoint."""
    metrics = result.metrics or {}
    config = result.config or {}
    lines = [f"{display_key(key)} = {lookup(config, key)!r}" for key in item.searched]
    if item.metric not in {f"{p}/episode_return_mean" for _, p, _ in EPISODE_GROUPS}:
        lines.append(f"{item.metric} = {lookup(metrics, item.metric)}")
    iterations = metrics.get("training_iteration")
    steps = metrics.get("num_env_steps_sampled_lifetime")
    seconds = metrics.get("time_total_s")
    if iterations is not None:
        after = f"{iterations} iteration(s)"
        after += f", {int(steps):,} env steps" if finite(steps) else ""
        after += f", {seconds:.0f} s" if finite(seconds) else ""
        lines.append(f"trained {after}")
    for group, prefix, efficiency_key in EPISODE_GROUPS:
        row = episodes.get(group)
        if row is None:
            if group == "evaluation" and config.get("evaluation_interval"):
                lines.append(
                    f"evaluation: none yet (every {config['evaluation_interval']} iterations)"
                )
            elif group == "training":
                lines.append("training: no episode ended yet")
            continue
        label = group
        if group == "evaluation" and _evaluates_unseen_levels(config):
            label = "evaluation (unseen levels)"
        lines.append(f"{label}: {_episode_line(row, prefix, efficiency_key)}")
    lines.append(f"logs (TensorBoard, result.json): {result.path}")
    if result.checkpoint is not None:
        lines.append(f"checkpoint: {result.checkpoint.path}")
    else:
        lines.append("checkpoint: none (save one with --checkpoint-at-end or --checkpoint-freq N)")
    return lines


def _episode_line(row: dict, prefix: str, efficiency_key: str) -> str:
    """'return 6.67, length 185.7, navigation efficiency 3.59 x1e-2 (mean of 3 episodes, ...)'."""
    parts = [f"return {_number(lookup(row, f'{prefix}/episode_return_mean'))}"]
    length = lookup(row, f"{prefix}/episode_len_mean")
    if finite(length):
        parts.append(f"length {_number(length)}")
    efficiency = lookup(row, efficiency_key)
    if finite(efficiency):
        parts.append(f"navigation efficiency {_number(efficiency)} x1e-2")
    count = lookup(row, f"{prefix}/num_episodes")
    lifetime = lookup(row, f"{prefix}/num_episodes_lifetime")
    where = f"iteration {row.get('training_iteration')}"
    if finite(count):
        where = f"mean of the {int(count)} episode(s) that ended in {where}"
    if finite(lifetime) and prefix == "env_runners":
        where += f"; {int(lifetime)} in all"
    return f"{', '.join(parts)} ({where})"


def _evaluates_unseen_levels(config: dict) -> bool:
    evaluation_env = (config.get("evaluation_config") or {}).get("env_config") or {}
    return evaluation_env.get("level_split") == "test"


def _print_next_steps(experiment_path: str, shown: list[Any]) -> None:
    print("next:")
    print(f"  tensorboard --logdir {experiment_path}")
    best = next((r for r in shown if r.checkpoint is not None), None)
    if best is not None:
        print(f"  rllib evaluate {best.checkpoint.path}")


def _ranked(results: Sequence[Result], metric: str, mode: str) -> list[Result]:
    """The trials that reported `metric` (last value), best first."""
    scored = [(v, r) for r in results if finite(v := lookup(r.metrics or {}, metric))]
    scored.sort(key=lambda pair: pair[0], reverse=mode == "max")
    return [r for _, r in scored]


def _print_failure(spec: ExperimentSpec, result: Result, trial_config: dict) -> None:
    from dve_rllib.algorithms.env_runner_watchdog import NoEnvRunnerError

    cause = root_cause(result.error)
    # A remote env runner that cannot create its env makes RLlib fail the
    # trial with an unrelated error (or none): the env's own comes from a
    # probe. NoEnvRunnerError ran the same probe and names what it raised.
    env_cause = None
    if not cause.startswith(f"{NoEnvRunnerError.__name__}:"):
        env_cause = env_creation_error(spec.env, dict(trial_config.get("env_config") or {}))
    if env_cause is not None:
        also = "" if env_cause == cause else f"; the trial itself reported {cause}"
        cause = f"{env_cause} (raised creating the env with this trial's env_config{also})"
    print_error(
        f"{spec.where}: trial {os.path.basename(result.path)} failed: "
        f"{cause}\n  (traceback: {os.path.join(result.path, 'error.txt')})"
    )


def root_cause(error: BaseException) -> str:
    """The innermost error behind a trial failure, as 'ValueError: message'.

    Tune hands back the trial's exception, often a RayTaskError or an actor
    error whose text is a whole remote traceback; the user needs its last
    'SomeError: message' line, e.g. the env's ValueError about env_config.
    """
    from ray.exceptions import RayError, RayTaskError

    current: BaseException = error
    for _ in range(20):  # chains are short; the bound guards against cycles
        if isinstance(current, RayTaskError) and current.cause is not None:
            nxt = current.cause
        else:
            nxt = current.__cause__
        if nxt is None or nxt is current:
            break
        current = nxt
    text = str(current).strip()
    if isinstance(current, RayError):  # its text is a remote traceback
        matches = re.findall(r"^(\w+(?:Error|Exception|Exit)): (.+)$", text, flags=re.MULTILINE)
        if matches:
            name, message = matches[-1]
            return f"{name}: {message}"
    first_line = text.splitlines()[0] if text else ""
    return f"{type(current).__name__}: {first_line}" if first_line else type(current).__name__


def display_key(key: str) -> str:
    """A param-space key as the YAML writes it (`to_dict()` says _model_config)."""
    prefix = "_model_config/"
    return "model_config/" + key[len(prefix) :] if key.startswith(prefix) else key


def lookup(nested: dict[str, Any], key: str) -> Any:
    """`nested['a']['b']` for key 'a/b' (a result key such as 'env_runners/num_episodes')."""
    if key in nested:  # flat keys such as 'dve/x' reported as such
        return nested[key]
    value: Any = nested
    for part in key.split("/"):
        if not isinstance(value, dict) or part not in value:
            return None
        value = value[part]
    return value


def flat_keys(nested: dict[str, Any], prefix: str = "") -> list[str]:
    keys = []
    for key, value in nested.items():
        path = f"{prefix}{key}"
        keys += flat_keys(value, f"{path}/") if isinstance(value, dict) else [path]
    return keys


def finite(value: Any) -> bool:
    """A finite number (numpy's too: results hold np.int64 counts)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def _number(value: Any) -> str:
    return f"{value:.4g}" if finite(value) else str(value)
