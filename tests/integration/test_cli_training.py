"""`rllib train file` end to end: real Tune + RLlib + ProcGen on the session's cluster."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from tests.cli.in_process import rllib as rllib_in_process
from tests.integration.small import (
    SMALL_NAVIGATION_FRAMES_MODEL,
    check_dve_metrics,
    target_absent_navigation_env,
)

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
# Shrinks a paper-sized tuned example to seconds on 2 CPUs: local learner,
# sampling in the trial's process (2 envs), 128-step batches, no separate eval runner.
TINY = {
    "num_learners": 0,
    "num_env_runners": 0,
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
        [sys.executable, "-m", "dve_rllib.cli.main", *args, "--ray-address", cluster.address],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
    )


def is_trial_dir(path: Path) -> bool:
    """A trial's directory (rllib train keeps its state copy in a hidden one beside them)."""
    return path.is_dir() and not path.name.startswith(".")


def trial_results(storage: Path, experiment: str) -> list[list[dict]]:
    """Per trial: the list of result.json rows."""
    trials = sorted(p for p in (storage / experiment).iterdir() if is_trial_dir(p))
    return [
        [json.loads(line) for line in (t / "result.json").read_text().splitlines() if line.strip()]
        for t in trials
    ]


def test_tiny_yaml_trains_and_writes_results_checkpoint_and_tensorboard(ray_cluster, tmp_path):
    env_config = {"env_name": "coinrun", "distribution_mode": "easy", "num_levels": 10}
    spec = {
        "tiny-coinrun": {
            "env": "procgen",
            "run": "DVEPPO",
            "stop": {"training_iteration": 1},
            "config": {
                **TINY,
                "env_config": env_config,
                "gym_env_vectorize_mode": "vector_entry_point",
                "dve_value_head": "scalar",
                # One episode on unseen levels after the iteration.
                "evaluation_interval": 1,
                "evaluation_duration": 1,
                "evaluation_duration_unit": "episodes",
                "evaluation_config": {"env_config": {**env_config, "level_split": "test"}},
            },
        }
    }
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(spec))
    storage = tmp_path / "results"
    done = rllib(
        "train",
        "file",
        str(path),
        "--storage-path",
        str(storage),
        "--checkpoint-at-end",  # the command-line override of the file's checkpoint_config
        cluster=ray_cluster,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    [rows] = trial_results(storage, "tiny-coinrun")
    assert rows[-1]["training_iteration"] == 1
    [trial_dir] = [p for p in (storage / "tiny-coinrun").iterdir() if is_trial_dir(p)]
    assert list(trial_dir.glob("events.out.tfevents.*")), "no TensorBoard event file"
    [checkpoint] = trial_dir.glob("checkpoint_*")

    # The summary: the trial's final episodes, where its logs and checkpoint
    # are, and what to run next.
    lines = done.stdout.splitlines()
    assert f"trial {trial_dir.name}" in lines, done.stdout
    summary = "\n".join(lines[lines.index(f"trial {trial_dir.name}") :])
    assert "  trained 1 iteration(s), " in summary, summary
    # 128 env steps may end no training episode yet; the evaluation plays one to its end.
    [training] = [line for line in lines if line.startswith("  training: ")]
    assert training == "  training: no episode ended yet" or (
        "(mean of the " in training and " episode(s) that ended in iteration 1; " in training
    ), summary
    [evaluation] = [line for line in lines if line.startswith("  evaluation (unseen levels): ")]
    assert evaluation.startswith("  evaluation (unseen levels): return "), summary
    assert "(mean of the 1 episode(s) that ended in iteration 1)" in evaluation, summary
    assert f"  logs (TensorBoard, result.json): {trial_dir}" in lines
    assert f"  checkpoint: {checkpoint}" in lines
    assert lines[-3:] == [
        "next:",
        f"  tensorboard --logdir {storage / 'tiny-coinrun'}",
        f"  rllib evaluate {checkpoint}",
    ]
    # The progress table names the storage path, not Ray's session directory.
    assert f"Result logdir: {storage / 'tiny-coinrun'}" in done.stdout
    assert "driver_artifacts" not in done.stdout
    # Piped: no colour codes, and none of the messages a user cannot act on.
    output = done.stdout + done.stderr
    assert "\x1b[" not in output
    for noise in ("on the new API stack", "RLModule(config=", "Install gputil", "Trainable.setup"):
        assert noise not in output, noise


# The mission's command. The Sparse DVE example is the same YAML with the "after"
# schedule (tests/test_tuned_examples.py checks every generated YAML's config).
@pytest.mark.parametrize("name", ["plunder_dve"])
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
    config = rows[-1]["config"]
    check_dve_metrics(
        learner, k1=config["dve_k1"], k2=config["dve_k2"], num_heads=config["dve_num_heads"]
    )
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
                **TINY,  # samples in the trial's process: two trials fit 2 CPUs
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


def test_bad_env_config_is_refused_by_the_driver_before_ray_starts(
    ray_cluster, tmp_path, capsys, monkeypatch
):
    # The env's own check (ProcGen's game list) runs in the driver: one line, exit 2,
    # nothing written, instead of a failed trial behind remote tracebacks. Refused
    # before Ray starts, so in this process.
    storage = tmp_path / "results"
    monkeypatch.chdir(REPO)
    status, _, err = rllib_in_process(
        capsys,
        "train",
        "file",
        "tuned_examples/plunder_dve.yaml",
        "--stop",
        json.dumps({"training_iteration": 1}),
        "--config",
        json.dumps({**TINY, "env_config": {"env_name": "plundr"}}),
        "--storage-path",
        str(storage),
        "--ray-address",
        ray_cluster.address,
    )
    assert status == 2, err
    [line] = err.strip().splitlines()
    assert line.startswith("rllib: error: tuned_examples/plunder_dve.yaml: ")
    assert "env_name 'plundr' is not allowed" in line and "did you mean 'plunder'?" in line
    assert not storage.exists()


def test_without_ray_address_it_starts_and_stops_its_own_loopback_instance(tmp_path):
    # The README's first command takes this path (no --ray-address): a new local
    # instance that the driver must be able to join, whatever auth mode Ray picks.
    env = {k: v for k, v in __import__("os").environ.items() if k != "RAY_AUTH_MODE"}
    config = {
        "num_env_runners": 0,
        "train_batch_size_per_learner": 256,
        "minibatch_size": 128,
        "num_epochs": 1,
    }
    completed = subprocess.run(
        [
            sys.executable,
            "-m",
            "dve_rllib.cli.main",
            "train",
            "--algo",
            "PPO",
            "--env",
            "CartPole-v1",
            "--stop",
            '{"training_iteration": 1}',
            "--config",
            json.dumps(config),
            "--ray-num-cpus",
            "1",
            "--storage-path",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=REPO,
        env=env,
    )
    assert completed.returncode == 0, completed.stderr[-3000:]
    assert "trained 1 iteration(s)" in completed.stdout
    assert "InvalidAuthToken" not in completed.stdout + completed.stderr
    assert (tmp_path / "PPO_CartPole-v1").is_dir()


def test_env_runners_whose_env_cannot_start_end_the_run_with_the_envs_error(ray_cluster, tmp_path):
    """DVEIMPALA with navigation targets absent from its only scene: exit 1, the env's error.

    The driver's env_config check passes (Fridge is a kitchen target); the
    env's first reset raises, so the one env runner never samples. RLlib
    only logs that and IMPALA would iterate at 0 env steps for ever; the
    watchdog's NoEnvRunnerError (after NO_ENV_RUNNER_LIMIT_S) ends the
    trial, and the summary names the env's own ValueError. The stop
    condition is far away, so only the bound can end the run.
    """
    import time

    from dve_rllib.algorithms.env_runner_watchdog import NO_ENV_RUNNER_LIMIT_S

    spec = {
        "nav-no-target": {
            "env": "navigation",
            "run": "DVEIMPALA",
            "stop": {"training_iteration": 100000},
            "config": {
                "num_learners": 0,
                "num_env_runners": 1,
                "num_envs_per_env_runner": 1,
                "rollout_fragment_length": 16,
                "train_batch_size_per_learner": 64,
                "min_time_s_per_iteration": 1,
                "evaluation_num_env_runners": 0,
                "env_config": target_absent_navigation_env(tmp_path / "lattices"),
                "model_config": SMALL_NAVIGATION_FRAMES_MODEL,
            },
        }
    }
    path = tmp_path / "nav.yaml"
    path.write_text(yaml.safe_dump(spec))
    started = time.monotonic()
    done = rllib(
        "train", "file", str(path), "--storage-path", str(tmp_path / "results"),
        cluster=ray_cluster, timeout=300,
    )  # fmt: skip
    took = time.monotonic() - started
    assert done.returncode == 1, done.stderr[-3000:]
    errors = [line for line in done.stderr.splitlines() if line.startswith("rllib: error: ")]
    assert len(errors) == 1, done.stderr[-3000:]
    assert " failed: NoEnvRunnerError: no env runner of 1 has sampled a step in " in errors[0]
    # The env's own error, not RLlib's or Tune's (the env runner's log above
    # it has the remote traceback, as Ray prints it).
    env_error = "ValueError: no scene among {'kitchen': ['miniworld_kitchen_1']} contains"
    assert f"raises {env_error}" in errors[0], errors[0]
    # The bound, plus the trial's start, a few iterations and the env probe
    # (about 80 s here on 2 busy cores; the probe may take up to its timeout).
    assert NO_ENV_RUNNER_LIMIT_S <= took < NO_ENV_RUNNER_LIMIT_S + 60, took
    print(f"env runners that cannot start: exit 1 after {took:.1f} s")
