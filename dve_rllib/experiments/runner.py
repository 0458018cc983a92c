"""Running an experiment with Ray Tune, or resuming one, and the checks that a resume needs.

`run_experiment` and `resume_experiment` each run one `PreparedExperiment`
on the Ray the process is connected to (Tune starts a local one if there is
none) and hand back Tune's `ResultGrid` with the `TrialWatch` that kept what
the summary needs; `resumable` checks, before Ray starts, what there is to
resume.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import TYPE_CHECKING

from dve_rllib import rllib_private
from dve_rllib.checkpoint.loading import check_checkpoint_files, verify_checkpoint
from dve_rllib.experiments.build import PreparedExperiment
from dve_rllib.experiments.console import print_warning
from dve_rllib.experiments.errors import ExperimentError
from dve_rllib.experiments.tune_state import TuneStateBackup

# Ray and Tune, and the modules built on them (progress, trial_watch), are
# imported inside the functions: the `rllib` parser imports this module.
if TYPE_CHECKING:
    from ray.tune import ResultGrid

    from dve_rllib.experiments.trial_watch import TrialWatch


def resumable(
    prepared: Sequence[PreparedExperiment], source: str, trust_checkpoint: bool = False
) -> dict[str, str]:
    """The experiments that --resume continues: name -> experiment directory.

    Each one is checked before Ray starts: Tune's state must be there
    (`Tuner.can_restore`), the file must name the algorithm it was run with,
    and the checkpoint each unfinished or failed trial continues from must
    be verified against its signed manifest (or `trust_checkpoint` given:
    then its problems are warnings) and readable. Tune's state files that a
    kill left broken are repaired first (`TuneStateBackup.recover`).
    Experiments of the file without saved state start from the beginning;
    if none has any, that is an error.
    """
    from ray import tune

    found = {}
    for item in prepared:
        path = experiment_dir(item.storage_path, item.spec.name)
        TuneStateBackup(path).recover(item.spec.where)
        if tune.Tuner.can_restore(path):
            _check_resumed_trials(item, path, trust_checkpoint)
            found[item.spec.name] = path
    if not found:
        paths = ", ".join(experiment_dir(item.storage_path, item.spec.name) for item in prepared)
        raise ExperimentError(
            f"--resume: nothing to resume at {paths}: expected the experiment directory with "
            f"Tune's saved state (tuner.pkl, experiment_state-*.json) that an earlier "
            f"'rllib train' of {source} wrote there; check --storage-path (or the "
            "experiment's storage_path)"
        )
    return found


def _check_resumed_trials(item: PreparedExperiment, path: str, trust: bool) -> None:
    """Checks what Tune would resume at `path`: the algorithm and the trials' checkpoints."""
    from ray.tune import ExperimentAnalysis

    try:
        trials = ExperimentAnalysis(path).trials
    except Exception as err:  # noqa: BLE001 (Tune raises what its JSON and pickle readers raise)
        text = " ".join(str(err).split()) or type(err).__name__
        raise ExperimentError(
            f"{item.spec.where}: --resume: cannot read Tune's experiment state in {path} "
            f"(experiment_state-*.json: {type(err).__name__}: {text}); the file is damaged: "
            "train anew under another --storage-path"
        ) from None
    names = {trial.trainable_name for trial in trials}
    if names and names != {item.spec.run}:
        raise ExperimentError(
            f"{item.spec.where}: --resume: {path} holds an experiment of "
            f"{' and '.join(sorted(names))}, but the file says 'run: {item.spec.run}'"
        )
    for trial in trials:
        if trial.status != "TERMINATED" and trial.checkpoint is not None:
            # A checkpoint is code: verified before anything in it is unpickled.
            for problem in verify_checkpoint(trial.checkpoint.path, trust=trust):
                print_warning(f"{problem} (resuming from it anyway: --trust-checkpoint)")
            check_checkpoint_files(trial.checkpoint.path)


def run_experiment(item: PreparedExperiment, verbose: int) -> tuple[ResultGrid, TrialWatch]:
    """Runs one experiment with `tune.Tuner`."""
    from ray import tune

    from dve_rllib.experiments.progress import progress_reporter
    from dve_rllib.experiments.trial_watch import TrialWatch

    # The new Tune output ignores a custom reporter, and the table it infers
    # shows none of RLlib's nested metrics.
    os.environ["RAY_AIR_NEW_OUTPUT"] = "0"
    spec = item.spec
    path = experiment_dir(item.storage_path, spec.name)
    watch = TrialWatch(spec.stop, path)
    tuner = tune.Tuner(
        item.algo_cls,
        param_space=item.algo_config,
        tune_config=tune.TuneConfig(
            num_samples=spec.num_samples,
            scheduler=item.scheduler,
            metric=item.metric if item.ranks_in_tune else None,
            mode=item.mode if item.ranks_in_tune else None,
        ),
        run_config=tune.RunConfig(
            name=spec.name,
            storage_path=item.storage_path,
            stop=spec.stop or None,
            checkpoint_config=tune.CheckpointConfig(**spec.checkpoint),
            failure_config=tune.FailureConfig(max_failures=spec.max_failures),
            verbose=min(verbose, 3),
            progress_reporter=progress_reporter(item, path),
            callbacks=[watch],
        ),
    )
    if not spec.stop:
        print_warning(f"{spec.where} has no stop criteria; it runs until interrupted")
    return tuner.fit(), watch


def resume_experiment(
    item: PreparedExperiment, path: str, verbose: int
) -> tuple[ResultGrid, TrialWatch]:
    """Continues one experiment with `tune.Tuner.restore`.

    Unfinished trials (running or pending when the driver died) and failed
    ones continue from their last checkpoint (`resume_errored`; a trial
    without one starts over); finished trials stay as they are. The stop
    criteria and config are the saved ones.
    """
    from ray import tune

    from dve_rllib.experiments.progress import progress_reporter
    from dve_rllib.experiments.trial_watch import TrialWatch

    os.environ["RAY_AIR_NEW_OUTPUT"] = "0"  # as in run_experiment: the classic reporter
    tuner = tune.Tuner.restore(
        path,
        trainable=item.algo_cls,
        resume_unfinished=True,
        resume_errored=True,
        restart_errored=False,
    )
    # Tune has no public accessor of the restored RunConfig; without it the
    # resume still runs, with the saved reporter and callbacks.
    run_config = rllib_private.restored_run_config(tuner)
    stop = run_config.stop if run_config is not None and isinstance(run_config.stop, dict) else {}
    watch = TrialWatch(stop or {}, path)
    if run_config is not None:
        # The saved callbacks are unpickled copies: the summary needs one it can read.
        run_config.callbacks = [watch]
        run_config.verbose = min(verbose, 3)
        run_config.progress_reporter = progress_reporter(item, path)
    print(f"resuming {path} (stop: {json.dumps(stop) if stop else 'none'})")
    return tuner.fit(), watch


def experiment_dir(storage_path: str, name: str) -> str:
    """Where Tune keeps the experiment `name` under `storage_path`."""
    return f"{storage_path.rstrip('/')}/{name}"
