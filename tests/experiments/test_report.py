"""The end-of-run summary on hand-made results, the trial watch and the progress table.

Nothing here starts Ray.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from dve_rllib.experiments import report
from dve_rllib.experiments.progress import ExperimentReporter, ranked_trials
from dve_rllib.experiments.trial_watch import TrialWatch


class Results(list):
    """A stand-in for tune.ResultGrid: its results and experiment_path."""

    experiment_path = "/runs/coinrun-short"


def result(name: str, ret: float, *, evaluation: bool = True, checkpoint: bool = True, **config):
    metrics = {
        "training_iteration": 20,
        "num_env_steps_sampled_lifetime": 40960.0,
        "time_total_s": 312.4,
        "env_runners": {
            "episode_return_mean": ret,
            "episode_len_mean": 185.66,
            "num_episodes": np.int64(3),  # as in the results Tune hands a callback
            "num_episodes_lifetime": 212.0,
        },
        "dve": {"train_navigation_efficiency_x1e-2": 3.59},
    }
    config = {
        "evaluation_interval": 10,
        "evaluation_config": {"env_config": {"level_split": "test"}},
        **config,
    }
    return SimpleNamespace(
        path=f"/runs/coinrun-short/{name}",
        metrics=metrics,
        config=config,
        checkpoint=SimpleNamespace(path=f"/runs/coinrun-short/{name}/checkpoint_000000")
        if checkpoint
        else None,
        error=None,
        evaluated=evaluation,
    )


def evaluated_row(iteration: int = 10) -> dict:
    return {
        "training_iteration": iteration,
        "evaluation": {
            "env_runners": {
                "episode_return_mean": 5.0,
                "episode_len_mean": 120.0,
                "num_episodes": 10,
            }
        },
        "dve": {"evaluation_navigation_efficiency_x1e-2": 4.17},
    }


def watch_of(*results) -> SimpleNamespace:
    episodes = {}
    for r in results:
        kept = {"training": r.metrics}
        if r.evaluated:
            kept["evaluation"] = evaluated_row()
        episodes[r.path] = kept
    return SimpleNamespace(episodes=episodes, failed_configs={})


def experiment_item(
    searched: list[str] | None = None, metric: str | None = None
) -> SimpleNamespace:
    spec = SimpleNamespace(
        name="coinrun-short",
        where="x.yaml: experiment 'coinrun-short'",
        env="procgen",
        run="DVEPPO",
    )
    return SimpleNamespace(
        spec=spec,
        searched=searched or [],
        metric=metric or "env_runners/episode_return_mean",
        mode="max",
    )


def test_summary_of_one_trial(capsys: pytest.CaptureFixture[str]) -> None:
    one = result("DVEPPO_procgen_0", 6.6667)
    assert not report.report(experiment_item(), Results([one]), watch_of(one))
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert "== coinrun-short: 1 trial(s), 0 failed; results in /runs/coinrun-short" in out
    assert "trial DVEPPO_procgen_0" in lines
    assert "  trained 20 iteration(s), 40,960 env steps, 312 s" in lines
    assert (
        "  training: return 6.667, length 185.7, navigation efficiency 3.59 x1e-2 "
        "(mean of the 3 episode(s) that ended in iteration 20; 212 in all)"
    ) in lines
    assert (
        "  evaluation (unseen levels): return 5, length 120, navigation efficiency 4.17 x1e-2 "
        "(mean of the 10 episode(s) that ended in iteration 10)"
    ) in lines
    assert "  logs (TensorBoard, result.json): /runs/coinrun-short/DVEPPO_procgen_0" in lines
    assert "  checkpoint: /runs/coinrun-short/DVEPPO_procgen_0/checkpoint_000000" in lines
    assert lines[-3:] == [
        "next:",
        "  tensorboard --logdir /runs/coinrun-short",
        "  rllib evaluate /runs/coinrun-short/DVEPPO_procgen_0/checkpoint_000000",
    ]


def test_summary_before_the_first_evaluation_and_without_checkpoint(
    capsys: pytest.CaptureFixture[str],
) -> None:
    one = result("t0", 1.0, evaluation=False, checkpoint=False)
    report.report(experiment_item(), Results([one]), watch_of(one))
    out = capsys.readouterr().out
    assert "  evaluation: none yet (every 10 iterations)" in out
    assert "  checkpoint: none (save one with --checkpoint-at-end or --checkpoint-freq N)" in out
    assert "rllib evaluate" not in out


def test_summary_ranks_a_search_and_shows_the_searched_values(
    capsys: pytest.CaptureFixture[str],
) -> None:
    low, high = result("t0", 1.0, dve_k1=0.05), result("t1", 8.0, dve_k1=0.5)
    report.report(experiment_item(searched=["dve_k1"]), Results([low, high]), watch_of(low, high))
    lines = capsys.readouterr().out.splitlines()
    best = lines.index("best trial (env_runners/episode_return_mean, max): t1")
    assert lines[best + 1] == "  dve_k1 = 0.5"
    assert "trial t0" in lines[best + 1 :]
    assert lines[-1] == "  rllib evaluate /runs/coinrun-short/t1/checkpoint_000000"


def test_summary_of_many_trials_shows_the_best(capsys: pytest.CaptureFixture[str]) -> None:
    many = [result(f"t{i}", float(i)) for i in range(report.SUMMARY_MAX_TRIALS + 2)]
    report.report(experiment_item(), Results(many), watch_of(*many))
    out = capsys.readouterr().out
    assert f"best trial (env_runners/episode_return_mean, max): t{len(many) - 1}" in out
    assert "trial t0" not in out
    assert f"({len(many) - 1} more finished trials: see TensorBoard)" in out


def test_summary_names_a_metric_of_its_own(capsys: pytest.CaptureFixture[str]) -> None:
    one = result("t0", 1.0)
    one.metrics["learners"] = {"default_policy": {"dve_cc_loss": 0.25}}
    item = experiment_item(metric="learners/default_policy/dve_cc_loss")
    report.report(item, Results([one]), watch_of(one))
    assert "  learners/default_policy/dve_cc_loss = 0.25" in capsys.readouterr().out


def test_trial_watch_keeps_the_last_result_with_episodes() -> None:
    watch = TrialWatch({"training_iteration": 3})
    trial = SimpleNamespace(path="/runs/x/t0", trial_id="t0")
    with_eval = {
        "training_iteration": 10,
        **evaluated_row(),
        "env_runners": {"episode_return_mean": 1.0},
    }
    without = {"training_iteration": 11, "env_runners": {"episode_return_mean": float("nan")}}
    for row in (with_eval, without):
        watch.on_trial_result(iteration=0, trials=[], trial=trial, result=row)
    assert watch.episodes["/runs/x/t0"] == {"training": with_eval, "evaluation": with_eval}


def test_trial_watch_warns_about_a_stop_key_never_reported(
    capsys: pytest.CaptureFixture[str],
) -> None:
    watch = TrialWatch({"episode_reward_mean": 100})
    trial = SimpleNamespace(path="/runs/x/t0", trial_id="t0")
    row = {"training_iteration": 1, "env_runners": {"episode_return_mean": 1.0}}
    watch.on_trial_result(iteration=0, trials=[], trial=trial, result=row)
    err = capsys.readouterr().err
    assert "rllib: warning: stop key 'episode_reward_mean' is not in the first result" in err
    assert "did you mean 'env_runners/episode_return_mean'?" in err


def test_the_progress_table_names_the_storage_path(capsys: pytest.CaptureFixture[str]) -> None:
    reporter = ExperimentReporter(experiment_path="/runs/coinrun-short", metric_columns=["x"])
    trial = SimpleNamespace(
        local_experiment_path="/tmp/ray/session_1/artifacts/driver_artifacts",
        status="RUNNING",
    )
    reporter._progress_str = lambda *a, **k: (
        f"== Status ==\nResult logdir: {trial.local_experiment_path}\nNumber of trials: 1"
    )
    reporter.report([trial], False)
    out = capsys.readouterr().out
    assert "Result logdir: /runs/coinrun-short" in out
    assert "driver_artifacts" not in out


def test_the_progress_table_ranks_trials_without_the_metric_last_instead_of_failing():
    # Tune's own sort (sort_by_metric) raised TypeError comparing None with a
    # number once a finished trial had no training episode yet beside one that had.
    def trial(name, result):
        return SimpleNamespace(name=name, last_result=result)

    trials = [
        trial("none", {"env_runners": {"episode_return_mean": None}}),
        trial("low", {"env_runners": {"episode_return_mean": 1.0}}),
        trial("missing", {}),
        trial("nan", {"env_runners/episode_return_mean": float("nan")}),
        trial("high", {"env_runners/episode_return_mean": 3.0}),
    ]
    metric = "env_runners/episode_return_mean"
    names = [t.name for t in ranked_trials(trials, metric, "max")]
    assert names == ["high", "low", "none", "missing", "nan"]
    names = [t.name for t in ranked_trials(trials, metric, "min")]
    assert names == ["low", "high", "none", "missing", "nan"]
    assert ranked_trials(trials, None, None) == trials
