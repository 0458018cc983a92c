"""The `rllib` console script on bad input: exit status 2, one clear message, nothing started.

Each case runs `python -m dve_rllib.cli.rllib train file ...` in a subprocess
with a fresh --storage-path under tmp_path and checks that the message names
the problem, that the storage path was never created, and that Ray was not
started. None of these start Ray (all validation happens before `ray.init`).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

GOOD = """\
cartpole:
  env: CartPole-v1
  run: PPO
  stop: {training_iteration: 1}
  config:
    num_env_runners: 0
    train_batch_size_per_learner: 256
    minibatch_size: 64
    num_epochs: 1
"""


def rllib(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "dve_rllib.cli.rllib", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
    )


def train_file(tmp_path: Path, yaml_text: str | None, *options: str) -> tuple[str, Path]:
    """Runs `rllib train file` on `yaml_text` and returns (stderr, storage path).

    Asserts what every bad-input case shares: exit status 2, the message on
    stderr, no storage directory, no Ray.
    """
    path = tmp_path / "exp.yaml"
    if yaml_text is not None:
        path.write_text(textwrap.dedent(yaml_text))
    storage = tmp_path / "results"
    completed = rllib(
        "train", "file", str(path), "--storage-path", str(storage), *options, cwd=tmp_path
    )
    assert completed.returncode == 2, completed.stderr
    assert "rllib: error: " in completed.stderr
    assert "Traceback" not in completed.stderr
    assert "Ray instance" not in completed.stderr + completed.stdout
    assert not storage.exists()
    return completed.stderr, storage


def test_help(tmp_path: Path) -> None:
    completed = rllib("--help", cwd=tmp_path)
    assert completed.returncode == 0
    assert "train" in completed.stdout


def test_train_file_help_explains_the_file_and_options(tmp_path: Path) -> None:
    completed = rllib("train", "file", "--help", cwd=tmp_path)
    assert completed.returncode == 0
    text = completed.stdout
    for word in [
        "--stop",
        "--config",
        "--storage-path",
        "--ray-address",
        "-v",
        "grid_search",
        "loguniform",
        "checkpoint_config",
        "num_samples",
        "127.0.0.1",
        "~/ray_results",
        "status 2",
    ]:
        assert word in text, word


def test_train_without_form_is_a_usage_error(tmp_path: Path) -> None:
    completed = rllib("train", cwd=tmp_path)
    assert completed.returncode == 2
    assert "rllib train file" in rllib("train", "--help", cwd=tmp_path).stdout


def test_missing_file(tmp_path: Path) -> None:
    stderr, _ = train_file(tmp_path, None)
    assert "exp.yaml: no such file" in stderr


def test_malformed_yaml(tmp_path: Path) -> None:
    stderr, _ = train_file(tmp_path, "cartpole:\n  env: [CartPole-v1\n  run: PPO\n")
    assert "exp.yaml: malformed YAML" in stderr and "line 3" in stderr


def test_top_level_is_not_a_mapping_of_experiments(tmp_path: Path) -> None:
    stderr, _ = train_file(tmp_path, "env: CartPole-v1\nrun: PPO\n")
    assert "the top level must map experiment names to experiments" in stderr


def test_unknown_experiment_key(tmp_path: Path) -> None:
    stderr, _ = train_file(tmp_path, GOOD + "  num_sample: 2\n")
    assert "experiment 'cartpole': unknown key 'num_sample'; did you mean 'num_samples'?" in stderr


def test_unknown_config_key_suggests_the_closest(tmp_path: Path) -> None:
    stderr, _ = train_file(tmp_path, GOOD + "    minibatch_sise: 64\n")
    assert "experiment 'cartpole': unknown config key 'minibatch_sise' for PPO" in stderr
    assert "did you mean 'minibatch_size' or" in stderr


def test_unknown_algorithm(tmp_path: Path) -> None:
    stderr, _ = train_file(tmp_path, GOOD.replace("run: PPO", "run: PPPO"))
    assert "unknown algorithm 'run: PPPO'; did you mean 'PPO'" in stderr


def test_unknown_env(tmp_path: Path) -> None:
    stderr, _ = train_file(tmp_path, GOOD.replace("CartPole-v1", "CartPool-v1"))
    assert "unknown environment 'env: CartPool-v1'; did you mean 'CartPole-v1'" in stderr


def test_bad_json_in_stop(tmp_path: Path) -> None:
    stderr, _ = train_file(tmp_path, GOOD, "--stop", "{training_iteration: 1}")
    assert "--stop: invalid JSON" in stderr


def test_bad_json_in_config(tmp_path: Path) -> None:
    stderr, _ = train_file(tmp_path, GOOD, "--config", '{"lr": 0.1,}')
    assert "--config: invalid JSON" in stderr


def test_stop_value_of_the_wrong_type(tmp_path: Path) -> None:
    stderr, _ = train_file(
        tmp_path, GOOD.replace("training_iteration: 1", "training_iteration: one")
    )
    assert "experiment 'cartpole': stop: 'training_iteration' is a string 'one'" in stderr
    assert "stop values must be numbers" in stderr


def test_config_value_of_the_wrong_type(tmp_path: Path) -> None:
    stderr, _ = train_file(tmp_path, GOOD, "--config", '{"num_env_runners": "two"}')
    assert "config key 'num_env_runners' has value 'two' (a string); must be a number" in stderr


def test_config_the_algorithm_rejects(tmp_path: Path) -> None:
    stderr, _ = train_file(
        tmp_path, GOOD, "--config", '{"minibatch_size": {"grid_search": [64, 512]}}'
    )
    assert "PPO rejects the config (with minibatch_size=512)" in stderr
    assert "`minibatch_size` (512) must be <= `train_batch_size_per_learner` (256)" in stderr


def test_bad_search_space(tmp_path: Path) -> None:
    stderr, _ = train_file(tmp_path, GOOD + "    lr: {loguniform: [0, 0.1]}\n")
    assert "config.lr: {loguniform: [0, 0.1]} is not a valid search space" in stderr


@pytest.mark.parametrize("storage_kind", ["option", "experiment key"])
def test_storage_path_that_is_a_file(tmp_path: Path, storage_kind: str) -> None:
    target = tmp_path / "a_file"
    target.write_text("")
    yaml_text = GOOD + (f"  storage_path: {target}\n" if storage_kind == "experiment key" else "")
    path = tmp_path / "exp.yaml"
    path.write_text(yaml_text)
    options = ["--storage-path", str(target)] if storage_kind == "option" else []
    completed = rllib("train", "file", str(path), *options, cwd=tmp_path)
    assert completed.returncode == 2
    assert f"storage path {target}: exists and is not a directory" in completed.stderr


@pytest.mark.parametrize(
    "override, message",
    [
        ('{"dve_num_heads": 0}', "dve_num_heads"),
        ('{"dve_k1": -1.0}', "dve_k1"),
        ('{"dve_cc_schedule": "sometimes"}', "dve_cc_schedule"),
    ],
)
def test_invalid_dve_option_of_a_tuned_example(tmp_path: Path, override: str, message: str) -> None:
    tuned = Path(__file__).resolve().parents[2] / "tuned_examples" / "plunder_sparse_dve.yaml"
    stderr, _ = train_file(tmp_path, tuned.read_text(), "--config", override)
    assert message in stderr
