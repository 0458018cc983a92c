"""`TrialWatch`, the Tune callback of a run: stop-key warnings, what the summary needs, state copies.

Imports Tune: the runner imports this module when a run starts.
"""

from __future__ import annotations

import difflib
import time
from typing import Any

from ray.tune import Callback

from dve_rllib.experiments.console import print_warning
from dve_rllib.experiments.report import EPISODE_GROUPS, finite, flat_keys, lookup
from dve_rllib.experiments.tune_state import TuneStateBackup

#: Seconds between two copies of Tune's state files during a run (see `TuneStateBackup`).
STATE_BACKUP_INTERVAL_S = 1.0


class TrialWatch(Callback):
    """A Tune callback for what Tune leaves unsaid, and for the summary.

    It warns when a stop key is missing from a trial's first result (Tune
    only logs that, and then trains forever); it keeps the config of each
    failed trial (`Result.config` is None for a trial that failed while
    being built); and it keeps, per trial, the last result with training
    and with evaluation episodes (an iteration may end none). With
    `experiment_path`, it keeps the last good copy of Tune's state files
    there (`TuneStateBackup.keep`) at most every STATE_BACKUP_INTERVAL_S
    seconds and at the experiment's end.
    """

    def __init__(self, stop: dict[str, float], experiment_path: str | None = None) -> None:
        self.stop = stop
        #: Trial path -> the config of the trial, for each failed trial.
        self.failed_configs: dict[str, dict] = {}
        #: Trial path -> EPISODE_GROUPS group -> the last result with such episodes.
        self.episodes: dict[str, dict[str, dict]] = {}
        self._seen: set[str] = set()
        self._state_backup = None if experiment_path is None else TuneStateBackup(experiment_path)
        self._next_backup = 0.0

    def on_step_end(self, iteration: int, trials: list[Any], **info: Any) -> None:
        if self._state_backup is not None and time.monotonic() >= self._next_backup:
            self._next_backup = time.monotonic() + STATE_BACKUP_INTERVAL_S
            self._state_backup.keep()

    def on_experiment_end(self, trials: list[Any], **info: Any) -> None:
        if self._state_backup is not None:
            self._state_backup.keep()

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
        for key in self.stop:
            if lookup(result, key) is None:
                close = difflib.get_close_matches(key, flat_keys(result), n=3, cutoff=0.6)
                hint = f"; did you mean {' or '.join(map(repr, close))}?" if close else ""
                print_warning(
                    f"stop key {key!r} is not in the first result of {trial}{hint} If it "
                    "is never reported, only the other stop criteria can end the trial."
                )

    def on_trial_error(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
        self.failed_configs[trial.path] = trial.config
