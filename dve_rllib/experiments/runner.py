"""Running an experiment with Ray Tune, or resuming one: the checks, the Tuner, its output.

`run_experiment` and `resume_experiment` each run one `PreparedExperiment`
on the Ray the process is connected to (Tune starts a local one if there is
none) and hand back Tune's `ResultGrid` with the `trial_watch` callback that
kept what the summary needs. `resource_problem` and `resumable` check,
before anything starts, that a trial fits the cluster and that there is
something to resume. Ray and Tune are imported inside the functions.
"""

from __future__ import annotations

import difflib
import glob
import io
import json
import os
import pickletools
import re
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from dve_rllib.experiments.build import PreparedExperiment
from dve_rllib.experiments.console import print_warning
from dve_rllib.experiments.errors import ExperimentError
from dve_rllib.experiments.report import EPISODE_GROUPS, display_key, finite, flat_keys, lookup

if TYPE_CHECKING:
    from ray.tune import Callback, ResultGrid

#: Seconds between progress tables; Tune's default of 5 s floods long runs.
PROGRESS_INTERVAL_S = 30

#: Where, in the experiment directory, the last good copy of each of Tune's
#: state files is kept (see `keep_good_state`), and how often it is renewed.
STATE_BACKUP_DIR = ".dve_last_good_state"
STATE_BACKUP_INTERVAL_S = 1.0
#: Tune's state files in the experiment directory: the trials
#: (experiment_state-<time>.json, JSON) and the search algorithm's
#: (basic-variant-state-<time>.json, a pickle despite its name); Tune's syncer
#: copies both from the driver's staging directory in place.
STATE_FILE_PATTERNS = ("experiment_state-*.json", "*-state-*.json")
#: The Tuner's own state (a pickle). Written once by a fresh run, but a
#: resumed run downloads it into its staging directory and Tune's syncer then
#: copies it back in place at every save, so a kill can cut it short too.
TUNER_FILE = "tuner.pkl"


def resumable(
    prepared: Sequence[PreparedExperiment], source: str, trust_checkpoint: bool = False
) -> dict[str, str]:
    """The experiments that --resume continues: name -> experiment directory.

    Each one is checked before Ray starts: Tune's state must be there
    (`Tuner.can_restore`), the file must name the algorithm it was run with,
    and the checkpoint each unfinished or failed trial continues from must
    be verified against its signed manifest (or `trust_checkpoint` given:
    then its problems are warnings) and readable. Experiments of the file without saved state (the run ended
    before it reached them) start from the beginning; if none has any, the
    path is wrong, and that is an error.
    """
    from ray import tune

    found = {}
    for item in prepared:
        path = experiment_dir(item.storage_path, item.spec.name)
        recover_state(path, item.spec.where)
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

    from dve_rllib.checkpoint.loading import check_checkpoint_files, verify_checkpoint
    from dve_rllib.experiments.console import print_warning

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


def _state_files(path: str) -> list[str]:
    names = set()
    for pattern in STATE_FILE_PATTERNS:
        names.update(os.path.basename(f) for f in glob.glob(os.path.join(path, pattern)))
    return sorted(names)


def _kept_files(path: str) -> list[str]:
    """The files `keep_good_state` keeps a whole copy of: Tune's state files and tuner.pkl."""
    tuner = [TUNER_FILE] if os.path.exists(os.path.join(path, TUNER_FILE)) else []
    return _state_files(path) + tuner


def _whole(path: str) -> bool:
    """Whether a state file of Tune's (or tuner.pkl) is whole: JSON for the trials, else a pickle."""
    try:
        with open(path, "rb") as stream:
            data = stream.read()
    except OSError:
        return False
    return _whole_data(os.path.basename(path), data)


def _whole_data(name: str, data: bytes) -> bool:
    """Whether `data`, the content of Tune's state file `name`, is whole.

    A pickle is read opcode by opcode: nothing is unpickled.
    """
    if name.startswith("experiment_state-"):
        try:
            json.loads(data)
        except ValueError:
            return False
        return True
    try:
        for _ in pickletools.genops(io.BytesIO(data)):
            pass
    except Exception:  # noqa: BLE001 (any parse error: cut short or not a pickle)
        return False
    return True


def _replace_atomically(source: str, target: str) -> None:
    """Copies `source` to `target` so that `target` is whole at every moment (rename)."""
    with open(source, "rb") as stream:
        _write_atomically(stream.read(), target)


def _write_atomically(data: bytes, target: str) -> None:
    partial = f"{target}.partial"
    with open(partial, "wb") as stream:
        stream.write(data)
        stream.flush()
        os.fsync(stream.fileno())
    os.replace(partial, target)


def keep_good_state(path: str, seen: dict[str, tuple[float, int]]) -> None:
    """Copies each of Tune's state files at `path` that changed and is whole to STATE_BACKUP_DIR.

    Tune rewrites experiment_state-*.json in place (its syncer copies the
    driver's file to the storage path), and a resumed run tuner.pkl too, so
    a kill during a write can leave one empty or cut short; each file is
    read once and checked whole before it is copied (the syncer is a thread
    that may start a rewrite at any moment); the copy is only ever replaced by rename,
    so it is always the last good state. `seen` holds (mtime, size) of the
    files already copied. Local storage paths only (a URI is left to Tune).
    """
    if "://" in path or not os.path.isdir(path):
        return
    backup = os.path.join(path, STATE_BACKUP_DIR)
    for name in _kept_files(path):
        live = os.path.join(path, name)
        try:
            stat = os.stat(live)
            if seen.get(name) == (stat.st_mtime, stat.st_size):
                continue
            # Read once: Tune's syncer (a thread of this driver) may start
            # rewriting the file between a check and a second read.
            with open(live, "rb") as stream:
                data = stream.read()
        except OSError:
            continue
        if not _whole_data(name, data):
            continue
        os.makedirs(backup, exist_ok=True)
        _write_atomically(data, os.path.join(backup, name))
        seen[name] = (stat.st_mtime, stat.st_size)


def recover_state(path: str, where: str) -> None:
    """Puts back the last good copy of each of Tune's state files that a kill left broken.

    A tuner.pkl without any experiment_state file (a kill before Tune's
    first save) is an error. A state file or tuner.pkl that is empty or cut
    short is replaced by its copy in STATE_BACKUP_DIR (with a warning naming
    both); without a good copy, a state file is moved aside when an older
    good one of its kind remains (Tune then reads that one, as it reads the
    newest), and otherwise --resume stops with an error naming the file:
    nothing can be recovered from it.
    """
    if "://" in path or not os.path.isdir(path):
        return
    backup = os.path.join(path, STATE_BACKUP_DIR)
    tuner = os.path.join(path, TUNER_FILE)
    if os.path.exists(tuner) and not _whole(tuner):
        if not _restore_kept_copy(tuner, backup):
            raise ExperimentError(
                f"{where}: --resume: {tuner} is empty or cut short (a kill while it was "
                "written) and no good copy of it was kept: nothing can be recovered; start "
                f"the experiment again without --resume after removing {path}"
            )
    saved = [n for n in _state_files(path) if n.startswith("experiment_state-")]
    if os.path.exists(tuner) and not saved:
        raise ExperimentError(
            f"{where}: --resume: {path} has Tune's tuner.pkl but no experiment_state-*.json "
            "(the run was killed before Tune first saved its trials): nothing can be "
            f"recovered; start the experiment again without --resume after removing {path}"
        )
    for name in _state_files(path):
        live = os.path.join(path, name)
        if _whole(live):
            continue
        if _restore_kept_copy(live, backup):
            continue
        # An older whole file of the same kind (a resumed run writes its own
        # experiment_state-<time>.json and basic-variant-state-<time>.json).
        kind = name[: name.index("state-") + len("state-")]
        others = [
            other
            for other in _state_files(path)
            if other != name and other.startswith(kind) and _whole(os.path.join(path, other))
        ]
        if others:
            os.replace(live, f"{live}.broken")
            print_warning(
                f"--resume: {live} was empty or cut short and no good copy was kept; "
                f"moved it to {live}.broken, Tune resumes from {others[-1]}"
            )
            continue
        raise ExperimentError(
            f"{where}: --resume: {live} is empty or cut short (the run was killed while Tune "
            "wrote it) and no good copy of it was kept: nothing can be recovered; start the "
            f"experiment again without --resume after removing {path}"
        )


def _restore_kept_copy(live: str, backup: str) -> bool:
    """Puts back the whole copy of `live` kept in `backup` (with a warning); False if none."""
    good = os.path.join(backup, os.path.basename(live))
    if not _whole(good):
        return False
    _replace_atomically(good, live)
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(os.path.getmtime(good)))
    print_warning(
        f"--resume: {live} was empty or cut short (a kill while Tune wrote it); "
        f"restored the last good copy, saved {when}, from {good}"
    )
    return True


def resume_experiment(item: PreparedExperiment, path: str, verbose: int) -> tuple[ResultGrid, Any]:
    """Continues one experiment with `tune.Tuner.restore`.

    Unfinished trials (running or pending when the driver died) and failed
    ones continue from their last checkpoint (`resume_errored`; a trial
    without one starts over); finished trials stay as they are. The stop
    criteria and config are the saved ones.
    """
    from ray import tune

    os.environ["RAY_AIR_NEW_OUTPUT"] = "0"  # as in run_experiment: the classic reporter
    tuner = tune.Tuner.restore(
        path,
        trainable=item.algo_cls,
        resume_unfinished=True,
        resume_errored=True,
        restart_errored=False,
    )
    run_config = _restored_run_config(tuner)
    stop = run_config.stop if run_config is not None and isinstance(run_config.stop, dict) else {}
    watch = trial_watch(stop or {}, path)
    if run_config is not None:
        # The saved callbacks are unpickled copies: the summary needs one it can read.
        run_config.callbacks = [watch]
        run_config.verbose = min(verbose, 3)
        run_config.progress_reporter = _progress_reporter(item, path)
    print(f"resuming {path} (stop: {json.dumps(stop) if stop else 'none'})")
    return tuner.fit(), watch


def _restored_run_config(tuner: Any) -> Any:
    """The RunConfig that `Tuner.restore` unpickled, or None.

    Tune has no public accessor; its `Tuner` keeps a `TunerInternal` whose
    `get_run_config()` returns the live object that `fit()` uses. Should
    that move, the resume still runs, with the saved reporter and callbacks.
    """
    from dve_rllib import rllib_private

    return rllib_private.restored_run_config(tuner)


def resource_problem(
    prepared: Sequence[PreparedExperiment],
    total: dict[str, float],
    has: str,
    only_named: bool = False,
) -> str | None:
    """Why a trial could never be placed on a cluster of `total` resources, or None.

    Tune would otherwise keep such a trial PENDING forever, e.g. PPO with
    num_env_runners: 2 needs 3 CPUs (one for the algorithm itself). With
    `only_named`, resources missing from `total` are not known, not absent.
    """
    for item in prepared:
        short = {
            k: v
            for k, v in item.resources.items()
            if (k in total or not only_named) and v > total.get(k, 0.0)
        }
        if short:
            have = {k: total.get(k, 0.0) for k in short}
            return (
                f"{item.spec.where}: one trial needs {_format_resources(item.resources)} "
                f"but {has} {_format_resources(have)}; lower num_env_runners, "
                "num_learners or their num_cpus_*/num_gpus_* settings (or raise --ray-num-cpus)"
            )
    return None


def _format_resources(resources: dict[str, float]) -> str:
    return ", ".join(f"{v:g} {k}" for k, v in sorted(resources.items()))


def run_experiment(item: PreparedExperiment, verbose: int) -> tuple[ResultGrid, Any]:
    """Runs one experiment with `tune.Tuner`."""
    from ray import tune

    # The new Tune output ignores a custom reporter, and the table it infers
    # shows none of RLlib's nested metrics.
    os.environ["RAY_AIR_NEW_OUTPUT"] = "0"
    spec = item.spec
    reporter = _progress_reporter(item, experiment_dir(item.storage_path, spec.name))
    watch = trial_watch(spec.stop, experiment_dir(item.storage_path, spec.name))
    tuner = tune.Tuner(
        item.algo_cls,
        param_space=item.algo_config,
        tune_config=tune.TuneConfig(
            num_samples=spec.num_samples,
            scheduler=item.scheduler,
            metric=item.metric if _rank_in_tune(item) else None,
            mode=item.mode if _rank_in_tune(item) else None,
        ),
        run_config=tune.RunConfig(
            name=spec.name,
            storage_path=item.storage_path,
            stop=spec.stop or None,
            checkpoint_config=tune.CheckpointConfig(**spec.checkpoint),
            failure_config=tune.FailureConfig(max_failures=spec.max_failures),
            verbose=min(verbose, 3),
            progress_reporter=reporter,
            callbacks=[watch],
        ),
    )
    if not spec.stop:
        print_warning(f"{spec.where} has no stop criteria; it runs until interrupted")
    return tuner.fit(), watch


def _rank_in_tune(item: PreparedExperiment) -> bool:
    # metric/mode go to TuneConfig only when asked for (or a scheduler needs
    # them): there Tune fails a trial whose result lacks the metric, and
    # RLlib reports no episode return before the first episode ends.
    spec = item.spec
    return spec.metric is not None or spec.mode is not None or item.scheduler is not None


def _progress_reporter(item: PreparedExperiment, experiment_path: str) -> Any:
    """The progress table of one experiment: RLlib's main metrics and the searched values."""
    rank_in_tune = _rank_in_tune(item)
    metric_columns = {
        "training_iteration": "iter",
        "time_total_s": "time (s)",
        "num_env_steps_sampled_lifetime": "env steps",
        "env_runners/episode_return_mean": "return",
        "env_runners/episode_len_mean": "ep. length",
    }
    metric_columns.setdefault(item.metric, item.metric)
    return _reporter(
        experiment_path=experiment_path,
        metric_columns=metric_columns,
        # An empty mapping would make Tune print the whole config as the best
        # trial's "parameters"; with nothing searched, the env says enough.
        parameter_columns={key: display_key(key) for key in item.searched} or {"env": "env"},
        max_report_frequency=PROGRESS_INTERVAL_S,
        # Tune's default prints the trial table only at the end below -vvv.
        print_intermediate_tables=True,
        metric=None if rank_in_tune else item.metric,
        mode=None if rank_in_tune else item.mode,
        # The reporter ranks the trials itself (ranked_trials): Tune's own sort
        # compares None with numbers and fails the run when a finished trial
        # never reported the metric (no training episode ended) beside one
        # that did.
        sort_by_metric=False,
        rank_by=item.metric,
        rank_mode=item.mode,
    )


def ranked_trials(trials: list[Any], metric: str | None, mode: str | None) -> list[Any]:
    """The trials best first by ``metric`` (``mode`` max or min); those without a number last."""
    if metric is None or mode not in ("max", "min"):
        return list(trials)

    def key(trial: Any) -> tuple[int, float]:
        result = getattr(trial, "last_result", None)
        value = lookup(result, metric) if isinstance(result, dict) else None
        if not finite(value):
            return (1, 0.0)
        return (0, -value if mode == "max" else value)

    return sorted(trials, key=key)  # stable: unranked trials keep their order


def _reporter(
    experiment_path: str, rank_by: str | None = None, rank_mode: str | None = None, **kwargs: Any
) -> Any:
    """Tune's CLIReporter, its "Result logdir" line naming where the results go.

    Tune prints the driver's staging directory in Ray's session temp dir
    there; the results, logs and checkpoints are under the storage path.
    `report` is the method a reporter overrides; `_progress_str` is the
    table CLIReporter.report prints.
    """
    from ray.tune import CLIReporter

    class Reporter(CLIReporter):
        def report(self, trials: list[Any], done: bool, *sys_info: str) -> None:
            # CLIReporter's private table builder (listed in dve_rllib.rllib_private).
            ranked = ranked_trials(trials, rank_by, rank_mode)
            text = self._progress_str(ranked, done, *sys_info)
            print(re.sub(r"(?m)^Result logdir: .*$", f"Result logdir: {experiment_path}", text))

    return Reporter(**kwargs)


def trial_watch(stop: dict[str, float], experiment_path: str | None = None) -> Callback:
    """A Tune callback for what Tune leaves unsaid, and for the summary.

    It warns when a stop key is missing from a trial's first result (Tune
    only logs that, buried in the progress output, and then trains forever,
    e.g. for the old-stack name episode_reward_mean); it keeps the config of
    each failed trial (`Result.config` comes from the last reported result
    and is None for a trial that failed while being built); and it keeps,
    per trial, the last result with training and with evaluation episodes:
    an evaluation runs only every `evaluation_interval` iterations, and an
    iteration may end no episode at all. With `experiment_path`, it keeps
    the last good copy of Tune's state files there (`keep_good_state`) at
    most every STATE_BACKUP_INTERVAL_S seconds and at the experiment's end.
    """
    from ray.tune import Callback

    class Watch(Callback):
        def __init__(self) -> None:
            self.failed_configs: dict[str, dict] = {}
            self.episodes: dict[str, dict[str, dict]] = {}
            self._seen: set[str] = set()
            self._state_seen: dict[str, tuple[float, int]] = {}
            self._next_backup = 0.0

        def on_step_end(self, iteration: int, trials: list[Any], **info: Any) -> None:
            if experiment_path is not None and time.monotonic() >= self._next_backup:
                self._next_backup = time.monotonic() + STATE_BACKUP_INTERVAL_S
                keep_good_state(experiment_path, self._state_seen)

        def on_experiment_end(self, trials: list[Any], **info: Any) -> None:
            if experiment_path is not None:
                keep_good_state(experiment_path, self._state_seen)

        def on_trial_result(
            self, iteration: int, trials: list[Any], trial: Any, result: dict, **info: Any
        ) -> None:
            kept = self.episodes.setdefault(trial.path, {})
            for group, prefix, _ in EPISODE_GROUPS:
                if finite(lookup(result, f"{prefix}/episode_return_mean")):
                    kept[group] = result
            if trial.trial_id not in self._seen:
                self._seen.add(trial.trial_id)
                self._check_stop_keys(trial, result)

        def _check_stop_keys(self, trial: Any, result: dict) -> None:
            for key in stop:
                if lookup(result, key) is None:
                    close = difflib.get_close_matches(key, flat_keys(result), n=3, cutoff=0.6)
                    hint = f"; did you mean {' or '.join(map(repr, close))}?" if close else ""
                    print_warning(
                        f"stop key {key!r} is not in the first result of {trial}{hint} If it "
                        "is never reported, only the other stop criteria can end the trial."
                    )

        def on_trial_error(
            self, iteration: int, trials: list[Any], trial: Any, **info: Any
        ) -> None:
            self.failed_configs[trial.path] = trial.config

    return Watch()


def experiment_dir(storage_path: str, name: str) -> str:
    return f"{storage_path.rstrip('/')}/{name}"
