"""`rllib train`: its forms, flags and old-CLI habits.

Nothing here starts Ray: the forms and flags are checked up to the validated
experiments (`train._prepare`). The summary and the output filters are the
library's (tests/experiments/test_report.py, test_output.py).
"""

from __future__ import annotations

import textwrap
from pathlib import Path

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
