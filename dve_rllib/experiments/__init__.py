"""Classic RLlib experiment files as a library: load, check and run them with Ray Tune.

An experiment file maps names to experiments (``name: {env, run, stop,
config, ...}``, the format of the `rllib` CLI that Ray 2.60 removed; see
docs/cli.md). `rllib train` is a thin command line over this package::

    from dve_rllib import experiments

    [spec] = experiments.load("tuned_examples/coinrun_short.yaml", stop={"training_iteration": 2})
    experiments.check(spec)                     # everything checkable before Ray starts
    results = experiments.run(                  # a ray.tune.ResultGrid
        "tuned_examples/coinrun_short.yaml",
        stop={"training_iteration": 2},
        config={"num_env_runners": 0},
        storage_path="results",
    )

Every problem is an `ExperimentError` (a ValueError) with the one-line
message `rllib train` prints, raised before Ray starts or anything is
written wherever it can be found that early.

The modules, by job: `files` (YAML and JSON, `ExperimentSpec`, overrides),
`search_spaces`, `schema` (config and checkpoint keys, value checks),
`env_configs`, `build` (algorithm, env, scheduler: `PreparedExperiment`),
`resources` (does a trial fit), `runner` (Tune's run and resume, the resume
checks), `tune_state` (the last good copy of Tune's state files),
`progress` (the progress table), `trial_watch` (the run's Tune callback),
`report` (the end-of-run summary, root causes of failures) and `console`
(message lines, colour, log filters). Importing the package imports no Ray.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from dve_rllib.experiments import report, resources, runner
from dve_rllib.experiments.build import PreparedExperiment, prepare_experiment
from dve_rllib.experiments.console import print_warning
from dve_rllib.experiments.errors import ExperimentError
from dve_rllib.experiments.files import (
    ExperimentSpec,
    apply_overrides,
    load_yaml,
    parse_experiments,
)

# Ray is imported inside `run`: importing the package (as the `rllib` parser
# does) imports no Ray.
if TYPE_CHECKING:
    from ray.tune import ResultGrid

__all__ = [
    "ExperimentError",
    "ExperimentSpec",
    "PreparedExperiment",
    "check",
    "load",
    "parse",
    "prepare",
    "run",
]

#: The keyword arguments of `parse`, `load`, `check` and `run` that override the file.
OVERRIDES = (
    "stop",
    "config",
    "storage_path",
    "num_samples",
    "checkpoint_freq",
    "checkpoint_at_end",
    "keep_checkpoints_num",
)

Experiments = str | os.PathLike[str] | ExperimentSpec | Sequence[ExperimentSpec]


def parse(
    data: Any,
    *,
    source: str = "<dict>",
    stop: Mapping[str, Any] | None = None,
    config: Mapping[str, Any] | None = None,
    storage_path: str | None = None,
    num_samples: int | None = None,
    checkpoint_freq: int | None = None,
    checkpoint_at_end: bool | None = None,
    keep_checkpoints_num: int | None = None,
) -> list[ExperimentSpec]:
    """The experiments of a loaded experiment file (a mapping of names to experiments).

    Args:
        data: What the YAML file holds: ``{name: {env, run, stop, config, ...}}``.
        source: The name of the file in messages (``"<source>: experiment 'name': ..."``).
        stop: Stop criteria replacing each experiment's (``--stop``).
        config: Config deep-merged over each experiment's, nested mappings key by
            key (``--config``); its ``env`` key replaces the experiment's env.
        storage_path: Where results go, replacing each experiment's ``storage_path``.
        num_samples: Replaces each experiment's ``num_samples``.
        checkpoint_freq: Replaces ``checkpoint_config.checkpoint_frequency``.
        checkpoint_at_end: Replaces ``checkpoint_config.checkpoint_at_end``.
        keep_checkpoints_num: Replaces ``checkpoint_config.num_to_keep``.

    Returns:
        One `ExperimentSpec` per experiment, in the file's order, overrides
        applied. Only the structure is checked here (no RLlib); `check` checks
        the rest.

    Raises:
        ExperimentError: the first problem, in one line.
    """
    overrides = {
        "stop": stop,
        "config": config,
        "storage_path": storage_path,
        "num_samples": num_samples,
        "checkpoint_freq": checkpoint_freq,
        "checkpoint_at_end": checkpoint_at_end,
        "keep_checkpoints_num": keep_checkpoints_num,
    }
    return [_override(spec, overrides) for spec in parse_experiments(data, source)]


def _override(spec: ExperimentSpec, overrides: Mapping[str, Any]) -> ExperimentSpec:
    """`spec` with the overrides of `parse` applied (None: keep the file's)."""
    keys = {k: overrides.get(k) for k in OVERRIDES[3:]}
    return apply_overrides(
        spec,
        stop=overrides.get("stop"),
        config=overrides.get("config"),
        storage_path=overrides.get("storage_path"),
        experiment_keys={k: v for k, v in keys.items() if v is not None},
    )


def load(path: str | os.PathLike[str], **overrides: Any) -> list[ExperimentSpec]:
    """The experiments of an experiment YAML file.

    Args:
        path: The file. Numbers such as ``1e-4`` are read as floats; a
            duplicated key is an error.
        **overrides: Those of `parse` (stop, config, storage_path, num_samples,
            checkpoint_freq, checkpoint_at_end, keep_checkpoints_num).

    Returns:
        One `ExperimentSpec` per experiment, in the file's order.

    Raises:
        ExperimentError: a missing or malformed file, or a problem of `parse`.
    """
    return parse(load_yaml(path), source=str(path), **overrides)


def prepare(spec: ExperimentSpec) -> PreparedExperiment:
    """One experiment resolved and validated for `tune.Tuner`, without starting Ray.

    Imports RLlib and registers dve_rllib's algorithms and envs. Checks the
    algorithm and env names, every config key and value (RLlib's own
    ``validate()`` on one variant per search-space candidate), the scheduler
    and its arguments and the storage path; creates nothing.

    Raises:
        ExperimentError: the first problem, in one line.
    """
    return prepare_experiment(spec)


def check(experiments: Experiments, **overrides: Any) -> list[PreparedExperiment]:
    """Checks experiments completely before anything runs; returns them prepared.

    Args:
        experiments: An experiment YAML file, an `ExperimentSpec` or a list of them.
        **overrides: Those of `parse`, applied to each experiment.

    Raises:
        ExperimentError: the first problem, in one line.
    """
    return [prepare(spec) for spec in _specs(experiments, overrides)]


def run(
    experiment: Experiments,
    *,
    name: str | None = None,
    resume: bool = False,
    trust_checkpoint: bool = False,
    verbose: int = 1,
    summary: bool = True,
    **overrides: Any,
) -> ResultGrid:
    """Runs (or resumes) one experiment with Ray Tune, as `rllib train` does.

    It runs on the Ray this process is connected to (call ``ray.init`` first
    to choose one); without one, Tune starts a local instance. Nothing starts
    before the experiment is checked (see `check`). A failed trial does not
    raise: its error is in the returned grid (``ResultGrid.errors``).

    Args:
        experiment: An experiment YAML file, or an `ExperimentSpec` (or a list
            of them). It must hold one experiment, or `name` picks one; to run
            several, call `run` for each of `load`'s specs.
        name: The experiment to run, of a file with several.
        resume: Continue the experiment saved under its storage path (after a
            crash or a kill) with Tune's restore, as ``rllib train --resume``:
            unfinished and failed trials go on from their last checkpoint with
            the saved config and stop criteria, so only ``storage_path`` may be
            overridden. Nothing saved there is an error.
        trust_checkpoint: With `resume`, continue from checkpoints that fail
            verification against their signed manifest (warnings instead of
            an error), as ``--trust-checkpoint``: a checkpoint is code.
        verbose: Tune's verbosity (0 silent, 1 the progress table, 2 trial
            starts and ends, 3 every result).
        summary: Print the end-of-run summary of `rllib train` (returns,
            episode lengths, logs, checkpoint, next commands).
        **overrides: Those of `parse` (stop, config, storage_path, num_samples,
            checkpoint_freq, checkpoint_at_end, keep_checkpoints_num).

    Returns:
        Tune's ``ResultGrid`` of the experiment's trials.

    Raises:
        ExperimentError: a problem found before the run starts, in one line.
    """
    import ray

    if resume:
        given = [k for k, v in overrides.items() if v is not None and k != "storage_path"]
        if given:
            raise ExperimentError(
                "resume=True continues the saved experiment with its own config, stop criteria "
                "and checkpoint settings (Tune's experiment state), so "
                f"{' and '.join(given)} cannot change them"
            )
    specs = _specs(experiment, overrides)
    if name is not None:
        specs = [spec for spec in specs if spec.name == name] or _no_such(specs, name)
    if len(specs) != 1:
        names = ", ".join(repr(spec.name) for spec in specs)
        raise ExperimentError(
            f"{specs[0].source}: {len(specs)} experiments ({names}); experiments.run runs "
            "one: pick it with name=..., or run each spec of experiments.load(...)"
        )
    item = prepare(specs[0])
    if ray.is_initialized():
        problem = resources.resource_problem([item], ray.cluster_resources(), "the Ray cluster has")
        if problem:
            print_warning(f"{problem} (waiting for the cluster to grow)")
    else:
        problem = resources.resource_problem(
            [item], {"CPU": float(os.cpu_count() or 1)}, "this machine has", only_named=True
        )
        if problem:
            raise ExperimentError(problem)
    if resume:
        path = runner.resumable([item], item.spec.source, trust_checkpoint)[item.spec.name]
        results, watch = runner.resume_experiment(item, path, verbose=verbose)
    else:
        results, watch = runner.run_experiment(item, verbose=verbose)
    if summary:
        report.report(item, results, watch)
    return results


def _specs(experiments: Experiments, overrides: Mapping[str, Any]) -> list[ExperimentSpec]:
    unknown = sorted(set(overrides) - set(OVERRIDES))
    if unknown:
        raise TypeError(f"unexpected keyword argument {unknown[0]!r}; overrides: {OVERRIDES}")
    if isinstance(experiments, str | os.PathLike):
        return load(experiments, **overrides)
    specs = [experiments] if isinstance(experiments, ExperimentSpec) else list(experiments)
    if not specs or not all(isinstance(spec, ExperimentSpec) for spec in specs):
        raise TypeError("expected an experiment file path, an ExperimentSpec or a list of them")
    return [_override(spec, overrides) for spec in specs]


def _no_such(specs: Sequence[ExperimentSpec], name: str) -> list[ExperimentSpec]:
    names = ", ".join(repr(spec.name) for spec in specs)
    raise ExperimentError(f"{specs[0].source}: no experiment {name!r}; it has {names}")
