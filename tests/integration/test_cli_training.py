"""`rllib train file` end to end: real Tune + RLlib + ProcGen on the session's cluster."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
# Shrinks a paper-sized tuned example to seconds on 2 CPUs: local learner,
# one env runner with 2 envs, 128-step batches, no separate eval runner.
TINY = {
    "num_learners": 0,
    "num_env_runners": 1,
    "num_envs_per_env_runner": 2,
    "rollout_fragment_length": 64,
    "train_batch_size_per_learner": 128,
    "minibatch_size": 64,
    "num_epochs": 1,
    "evaluation_num_env_runners": 0,
    "env_config": {"distribution_mode": "easy"},
}


def rllib(*args: str, cluster, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "dve_rllib.cli.rllib", *args, "--ray-address", cluster.address],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
    )


def trial_results(storage: Path, experiment: str) -> list[list[dict]]:
    """Per trial: the list of result.json rows."""
    trials = sorted(p for p in (storage / experiment).iterdir() if p.is_dir())
    return [
        [json.loads(line) for line in (t / "result.json").read_text().splitlines() if line.strip()]
        for t in trials
    ]


def test_tiny_yaml_trains_and_writes_results_checkpoint_and_tensorboard(ray_cluster, tmp_path):
    spec = {
        "tiny-coinrun": {
            "env": "procgen",
            "run": "DVEPPO",
            "stop": {"training_iteration": 1},
            "checkpoint_config": {"checkpoint_at_end": True},
            "config": {
                **TINY,
                "env_config": {
                    "env_name": "coinrun",
                    "distribution_mode": "easy",
                    "num_levels": 10,
                },
                "gym_env_vectorize_mode": "vector_entry_point",
                "dve_value_head": "scalar",
            },
        }
    }
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(spec))
    storage = tmp_path / "results"
    done = rllib("train", "file", str(path), "--storage-path", str(storage), cluster=ray_cluster)
    assert done.returncode == 0, done.stderr[-3000:]
    [rows] = trial_results(storage, "tiny-coinrun")
    assert rows[-1]["training_iteration"] == 1
    trial_dir = next(p for p in (storage / "tiny-coinrun").iterdir() if p.is_dir())
    assert list(trial_dir.glob("events.out.tfevents.*")), "no TensorBoard event file"
    assert list(trial_dir.glob("checkpoint_*")), "no checkpoint"
    assert "best trial" in done.stdout


@pytest.mark.parametrize("name", ["plunder_dve", "plunder_sparse_dve"])
def test_plunder_tuned_examples_run_one_iteration_with_dve_metrics(ray_cluster, tmp_path, name):
    storage = tmp_path / "results"
    done = rllib(
        "train",
        "file",
        f"tuned_examples/{name}.yaml",
        "--stop",
        json.dumps({"training_iteration": 1}),
        "--config",
        json.dumps(TINY),
        "--storage-path",
        str(storage),
        cluster=ray_cluster,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    experiment = name.replace("_", "-")
    [rows] = trial_results(storage, experiment)
    learner = rows[-1]["learners"]["default_policy"]
    for key in (
        "dve_confusion",
        "dve_contribution",
        "dve_cc_loss",
        "dve_cc_active",
        "dve_head_usage_0",
    ):
        assert key in learner, key
    assert 1 / 3 - 1e-6 <= learner["dve_confusion"] <= 1 + 1e-6
    # Class 2: L_CC only after 50M steps of DVE pre-training, so off here.
    assert learner["dve_cc_active"] == 0.0
    assert rows[-1]["config"]["dve_cc_schedule"] == ("after" if "sparse" in name else "off")


def test_two_trial_tune_search_over_k1_reports_the_best_trial(ray_cluster, tmp_path):
    spec = {
        "k1-search": {
            "env": "procgen",
            "run": "DVEPPO",
            "metric": "learners/default_policy/dve_cc_loss",
            "mode": "min",
            "scheduler": {
                "type": "asha",
                "time_attr": "training_iteration",
                "max_t": 1,
                "grace_period": 1,
            },
            "stop": {"training_iteration": 1},
            "config": {
                **TINY,
                "num_env_runners": 0,  # sample in the trial's process: two trials fit 2 CPUs
                "env_config": {
                    "env_name": "coinrun",
                    "distribution_mode": "easy",
                    "num_levels": 10,
                },
                "gym_env_vectorize_mode": "vector_entry_point",
                "dve_value_head": "dve",
                "dve_cc_schedule": "always",
                "dve_k1": {"grid_search": [0.05, 0.5]},
            },
        }
    }
    path = tmp_path / "search.yaml"
    path.write_text(yaml.safe_dump(spec))
    storage = tmp_path / "results"
    done = rllib("train", "file", str(path), "--storage-path", str(storage), cluster=ray_cluster)
    assert done.returncode == 0, done.stderr[-3000:]
    trials = trial_results(storage, "k1-search")
    assert sorted(rows[-1]["config"]["dve_k1"] for rows in trials) == [0.05, 0.5]
    losses = {
        rows[-1]["config"]["dve_k1"]: rows[-1]["learners"]["default_policy"]["dve_cc_loss"]
        for rows in trials
    }
    best_k1 = min(losses, key=losses.get)
    assert "best trial" in done.stdout
    assert f"dve_k1 = {best_k1}" in done.stdout


def test_bad_env_config_fails_with_the_env_error_and_nonzero_exit(ray_cluster, tmp_path):
    storage = tmp_path / "results"
    done = rllib(
        "train",
        "file",
        "tuned_examples/plunder_dve.yaml",
        "--stop",
        json.dumps({"training_iteration": 1}),
        "--config",
        json.dumps({**TINY, "env_config": {"env_name": "plundr"}}),
        "--storage-path",
        str(storage),
        cluster=ray_cluster,
    )
    assert done.returncode != 0
    assert "env_name" in done.stderr and "plundr" in done.stderr and "not allowed" in done.stderr
