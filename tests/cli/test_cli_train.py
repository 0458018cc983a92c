"""`rllib train`: its forms, flags and old-CLI habits, the end-of-run summary, quiet output.

Nothing here starts Ray: the forms and flags are checked up to the validated
experiments (`train._prepare`), the summary on hand-made results.
"""

from __future__ import annotations

import io
import logging
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from dve_rllib.cli import train
from dve_rllib.cli.main import build_parser
from tests.cli.in_process import rllib

GOOD = textwrap.dedent(
    """\
    cartpole:
      env: CartPole-v1
      run: PPO
      stop: {training_iteration: 1}
      checkpoint_config: {checkpoint_frequency: 50, num_to_keep: 5}
      config:
        num_env_runners: 0
        train_batch_size_per_learner: 256
        minibatch_size: 64
        num_epochs: 1
    """
)


def prepared(*args: str) -> list:
    """The validated experiments `rllib train ARGS` would run (imports RLlib, starts nothing)."""
    parsed = build_parser().parse_args(["train", *args])
    return train._prepare(*train.experiments_of(parsed), parsed)


@pytest.fixture
def good(tmp_path: Path) -> Path:
    path = tmp_path / "good.yaml"
    path.write_text(GOOD)
    return path


# --------------------------------------------------------------------------
# Forms: `train file PATH`, old habits, --algo/--env
# --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "form", [["file", "{path}"], ["{path}"], ["-f", "{path}"], ["--file", "{path}"]]
)
def test_every_file_form_reads_the_file(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, form: list[str]
) -> None:
    path = tmp_path / "exp.yaml"
    path.write_text(GOOD + "    minibatch_sise: 64\n")
    args = [word.format(path=path) for word in form]
    status, _, err = rllib(capsys, "train", *args, "--storage-path", str(tmp_path / "out"))
    assert status == 2
    assert f"{path}: experiment 'cartpole': unknown config key 'minibatch_sise'" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["file"], "rllib train file: missing PATH; use: rllib train file PATH"),
        (["a.yaml", "b.yaml"], "unexpected arguments 'b.yaml'; use: rllib train file a.yaml"),
        (["file", "a.yaml", "-f", "b.yaml"], "give the file once: rllib train file b.yaml"),
        (["--algo", "PPO"], "missing --env; use: rllib train file PATH, or rllib train --algo"),
        (["--env", "CartPole-v1"], "missing --algo; use:"),
        (["file", "{good}", "--algo", "PPO"], "--algo/--env train without a file"),
        (["file", "{good}", "--env", "Pendulum-v1"], 'use --config \'{"env": "NAME"}\''),
        (
            ["file", "{good}", "--ray-address", "127.0.0.1:1", "--ray-num-cpus", "2"],
            "--ray-num-cpus/--ray-num-gpus size the local Ray instance",
        ),
    ],
)
def test_usage_errors_say_what_to_type(
    capsys: pytest.CaptureFixture[str], good: Path, args: list[str], expected: str
) -> None:
    status, _, err = rllib(capsys, "train", *[a.format(good=good) for a in args])
    assert status == 2
    assert err.startswith("rllib: error: ") and expected in err


@pytest.mark.parametrize(
    "args",
    [
        ["--checkpoint-freq", "-1"],
        ["--checkpoint-freq", "often"],
        ["--keep-checkpoints-num", "0"],
        ["--num-samples", "0"],
        ["--ray-num-cpus", "0"],
        ["--ray-num-gpus", "-1"],
    ],
)
def test_bad_flag_values_are_usage_errors(
    capsys: pytest.CaptureFixture[str], good: Path, args: list[str]
) -> None:
    status, _, err = rllib(capsys, "train", "file", str(good), *args)
    assert status == 2
    assert f"argument {args[0]}: must be an integer" in err


def test_algo_and_env_make_one_experiment() -> None:
    [item] = prepared(
        "--algo",
        "PPO",
        "--env",
        "CartPole-v1",
        "--stop",
        '{"training_iteration": 2}',
        "--config",
        '{"num_env_runners": 0, "lr": 0.001}',
        "--checkpoint-at-end",
    )
    assert (item.spec.name, item.spec.run, item.spec.env) == (
        "PPO_CartPole-v1",
        "PPO",
        "CartPole-v1",
    )
    assert item.spec.where == "command line: experiment 'PPO_CartPole-v1'"
    assert item.spec.stop == {"training_iteration": 2}
    assert item.algo_config.lr == 0.001 and item.algo_config.num_env_runners == 0
    assert item.spec.checkpoint == {"checkpoint_at_end": True}


def test_run_is_the_old_name_of_algo(capsys: pytest.CaptureFixture[str]) -> None:
    status, _, err = rllib(capsys, "train", "--run", "PPPO", "--env", "CartPole-v1")
    assert status == 2
    assert "command line: experiment 'PPPO_CartPole-v1': unknown algorithm 'run: PPPO'" in err


def test_algo_and_env_are_validated_like_a_file(capsys: pytest.CaptureFixture[str]) -> None:
    status, _, err = rllib(
        capsys, "train", "--algo", "PPO", "--env", "CartPole-v1", "--config", '{"lrr": 1}'
    )
    assert status == 2
    assert "unknown config key 'lrr' for PPO; did you mean 'lr'" in err


# --------------------------------------------------------------------------
# Experiment-level overrides
# --------------------------------------------------------------------------


def test_checkpoint_and_sample_flags_override_every_experiment(tmp_path: Path) -> None:
    path = tmp_path / "two.yaml"
    path.write_text(GOOD + GOOD.replace("cartpole:", "cartpole-2:"))
    items = prepared(
        "file",
        str(path),
        "--checkpoint-freq",
        "5",
        "--no-checkpoint-at-end",
        "--keep-checkpoints-num",
        "2",
        "--num-samples",
        "3",
    )
    assert [i.spec.name for i in items] == ["cartpole", "cartpole-2"]
    for item in items:
        assert item.spec.checkpoint == {
            "checkpoint_frequency": 5,
            "num_to_keep": 2,
            "checkpoint_at_end": False,
        }
        assert item.spec.num_samples == 3


def test_without_flags_the_files_keys_stay(good: Path) -> None:
    [item] = prepared("file", str(good))
    assert item.spec.checkpoint == {"checkpoint_frequency": 50, "num_to_keep": 5}
    assert item.spec.num_samples == 1


# --------------------------------------------------------------------------
# The summary
# --------------------------------------------------------------------------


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
    assert not train.report(experiment_item(), Results([one]), watch_of(one))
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
    train.report(experiment_item(), Results([one]), watch_of(one))
    out = capsys.readouterr().out
    assert "  evaluation: none yet (every 10 iterations)" in out
    assert "  checkpoint: none (save one with --checkpoint-at-end or --checkpoint-freq N)" in out
    assert "rllib evaluate" not in out


def test_summary_ranks_a_search_and_shows_the_searched_values(
    capsys: pytest.CaptureFixture[str],
) -> None:
    low, high = result("t0", 1.0, dve_k1=0.05), result("t1", 8.0, dve_k1=0.5)
    train.report(experiment_item(searched=["dve_k1"]), Results([low, high]), watch_of(low, high))
    lines = capsys.readouterr().out.splitlines()
    best = lines.index("best trial (env_runners/episode_return_mean, max): t1")
    assert lines[best + 1] == "  dve_k1 = 0.5"
    assert "trial t0" in lines[best + 1 :]
    assert lines[-1] == "  rllib evaluate /runs/coinrun-short/t1/checkpoint_000000"


def test_summary_of_many_trials_shows_the_best(capsys: pytest.CaptureFixture[str]) -> None:
    many = [result(f"t{i}", float(i)) for i in range(train.SUMMARY_MAX_TRIALS + 2)]
    train.report(experiment_item(), Results(many), watch_of(*many))
    out = capsys.readouterr().out
    assert f"best trial (env_runners/episode_return_mean, max): t{len(many) - 1}" in out
    assert "trial t0" not in out
    assert f"({len(many) - 1} more finished trials: see TensorBoard)" in out


def test_summary_names_a_metric_of_its_own(capsys: pytest.CaptureFixture[str]) -> None:
    one = result("t0", 1.0)
    one.metrics["learners"] = {"default_policy": {"dve_cc_loss": 0.25}}
    item = experiment_item(metric="learners/default_policy/dve_cc_loss")
    train.report(item, Results([one]), watch_of(one))
    assert "  learners/default_policy/dve_cc_loss = 0.25" in capsys.readouterr().out


def test_trial_watch_keeps_the_last_result_with_episodes() -> None:
    watch = train.trial_watch({"training_iteration": 3})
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
    watch = train.trial_watch({"episode_reward_mean": 100})
    trial = SimpleNamespace(path="/runs/x/t0", trial_id="t0")
    row = {"training_iteration": 1, "env_runners": {"episode_return_mean": 1.0}}
    watch.on_trial_result(iteration=0, trials=[], trial=trial, result=row)
    err = capsys.readouterr().err
    assert "rllib: warning: stop key 'episode_reward_mean' is not in the first result" in err
    assert "did you mean 'env_runners/episode_return_mean'?" in err


def test_the_progress_table_names_the_storage_path(capsys: pytest.CaptureFixture[str]) -> None:
    reporter = train._reporter(experiment_path="/runs/coinrun-short", metric_columns=["x"])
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


# --------------------------------------------------------------------------
# Colour and noise
# --------------------------------------------------------------------------


def test_no_colour_codes_on_a_stream_that_is_not_a_terminal(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    stream = io.StringIO()
    monkeypatch.setattr(sys, "stdout", stream)
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    monkeypatch.delenv("RAY_COLOR_PREFIX", raising=False)
    train.plain_output()
    train.plain_output()  # twice wraps once
    print("\x1b[36m(DVEPPO pid=1)\x1b[0m hello \x1b[32m[repeated 2x]\x1b[0m")
    assert stream.getvalue() == "(DVEPPO pid=1) hello [repeated 2x]\n"
    import os

    assert os.environ["RAY_COLOR_PREFIX"] == "0"


def test_quiet_logs_drops_only_the_listed_messages(caplog: pytest.LogCaptureFixture) -> None:
    logger = logging.getLogger("dve_rllib.test_quiet")
    train.quiet_logs([("dve_rllib.test_quiet", "You are running ")])
    with caplog.at_level(logging.INFO, logger="dve_rllib.test_quiet"):
        logger.warning("You are running DVEPPO on the new API stack! ...")
        logger.warning("Something that matters")
    assert [r.getMessage() for r in caplog.records] == ["Something that matters"]


def test_the_worker_hook_runs_without_dve_rllib(tmp_path: Path) -> None:
    # Ray pickles the hook for workers that may not have dve_rllib installed.
    from ray import cloudpickle

    hook = tmp_path / "hook.pkl"
    hook.write_bytes(cloudpickle.dumps(train.worker_setup_hook([("w", "noise")])))
    code = textwrap.dedent(
        f"""
        import logging, pickle, sys
        sys.modules["dve_rllib"] = None  # importing dve_rllib now fails
        pickle.loads(open({str(hook)!r}, "rb").read())()
        logging.basicConfig(format="%(message)s")
        logging.getLogger("w").warning("noise from RLlib")
        logging.getLogger("w").warning("kept")
        """
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stderr.splitlines() == ["kept"]


def test_the_quiet_rules_name_real_ray_loggers() -> None:
    # A rule for a logger Ray no longer has would silently stop working.
    import importlib

    for name, _ in train.QUIET_LOGS:
        module = importlib.import_module(name)
        assert getattr(module, "logger", None) is logging.getLogger(name), name
