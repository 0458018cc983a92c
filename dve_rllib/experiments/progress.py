"""The progress table of a run: Tune's CLIReporter with RLlib's main metrics and the searched values.

`progress_reporter` builds the `ExperimentReporter` of one experiment; it
ranks the trials itself (`ranked_trials`) and names the storage path as the
table's "Result logdir". Imports Tune: the runner imports this module when
a run starts.
"""

from __future__ import annotations

import re
from typing import Any

from ray.tune import CLIReporter

from dve_rllib import rllib_private
from dve_rllib.experiments.build import PreparedExperiment
from dve_rllib.experiments.report import display_key, finite, lookup

#: Seconds between progress tables; Tune's default of 5 s floods long runs.
PROGRESS_INTERVAL_S = 30


class ExperimentReporter(CLIReporter):
    """Tune's CLIReporter, trials ranked by `rank_by`, its "Result logdir" line the storage path.

    Tune prints the driver's staging directory in Ray's session temp dir
    there; the results, logs and checkpoints are under `experiment_path`.
    """

    def __init__(
        self,
        experiment_path: str,
        rank_by: str | None = None,
        rank_mode: str | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self.experiment_path = experiment_path
        self.rank_by = rank_by
        self.rank_mode = rank_mode

    def report(self, trials: list[Any], done: bool, *sys_info: str) -> None:
        ranked = ranked_trials(trials, self.rank_by, self.rank_mode)
        text = rllib_private.progress_table(self, ranked, done, *sys_info)
        print(re.sub(r"(?m)^Result logdir: .*$", f"Result logdir: {self.experiment_path}", text))


def progress_reporter(item: PreparedExperiment, experiment_path: str) -> ExperimentReporter:
    """The progress table of one experiment: RLlib's main metrics and the searched values."""
    metric_columns = {
        "training_iteration": "iter",
        "time_total_s": "time (s)",
        "num_env_steps_sampled_lifetime": "env steps",
        "env_runners/episode_return_mean": "return",
        "env_runners/episode_len_mean": "ep. length",
    }
    metric_columns.setdefault(item.metric, item.metric)
    return ExperimentReporter(
        experiment_path=experiment_path,
        metric_columns=metric_columns,
        # An empty mapping would make Tune print the whole config as the best
        # trial's "parameters"; with nothing searched, the env says enough.
        parameter_columns={key: display_key(key) for key in item.searched} or {"env": "env"},
        max_report_frequency=PROGRESS_INTERVAL_S,
        # Tune's default prints the trial table only at the end below -vvv.
        print_intermediate_tables=True,
        metric=None if item.ranks_in_tune else item.metric,
        mode=None if item.ranks_in_tune else item.mode,
        # Tune's own sort compares None with numbers and fails the run when a
        # finished trial never reported the metric beside one that did.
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
