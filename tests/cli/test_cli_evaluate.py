"""``rllib evaluate``: errors in-process; a real tiny DVEPPO checkpoint, a trial directory and a
real plain-RLlib PPO checkpoint (slow, on the session's Ray cluster)."""

from __future__ import annotations

import json
import shutil

import pytest

from dve_rllib.cli.main import main
from tests.fresh_interpreter import modules_loaded_by, top_level


def test_building_the_parsers_imports_neither_ray_nor_torch_sklearn_or_matplotlib():
    code = (
        "import argparse\n"
        "from dve_rllib.cli import analyze, evaluate, results\n"
        "commands = argparse.ArgumentParser().add_subparsers()\n"
        "for module in (evaluate, results, analyze):\n"
        "    module.add_parser(commands)\n"
    )
    heavy = ("ray", "torch", "sklearn", "matplotlib", "pandas")
    assert top_level(modules_loaded_by(code), heavy) == []


def test_missing_path_and_non_checkpoint_exit_2(tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "nope")]) == 2
    assert f"{tmp_path / 'nope'}: no such checkpoint" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["evaluate", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'empty'}: not an RLlib algorithm checkpoint" in err


def test_an_experiment_directory_with_several_trials_exits_2_listing_them(tmp_path, capsys):
    for trial in ("PPO_a", "PPO_b"):
        (tmp_path / "exp" / trial / "checkpoint_000000").mkdir(parents=True)
        (tmp_path / "exp" / trial / "params.json").write_text("{}")
    assert main(["evaluate", str(tmp_path / "exp")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(
        f"rllib: error: {tmp_path / 'exp'}: an experiment directory with 2 trials"
    )
    assert "PPO_a (1 checkpoints), PPO_b (1 checkpoints)" in err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--episodes", "0"], "argument --episodes: must be an integer >= 1, got '0'"),
        (["--num-envs", "-1"], "argument --num-envs: must be an integer >= 1, got '-1'"),
        (["--levels", "unseen"], "argument --levels: invalid choice: 'unseen'"),
        (["--gif-episodes", "0"], "argument --gif-episodes: must be an integer >= 1, got '0'"),
        (["--seed", "x"], "argument --seed: must be an integer, got 'x'"),
    ],
)
def test_bad_options_are_usage_errors(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as exit_info:
        main(["evaluate", str(tmp_path), *argv])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.slow
def test_evaluate_reports_the_metrics_per_level_and_writes_json_and_gif(
    tiny_checkpoint, tmp_path, capsys
):
    out, gif = tmp_path / "eval.json", tmp_path / "eval.gif"
    code = main(
        [
            "evaluate",
            tiny_checkpoint,
            "--episodes",
            "4",
            "--num-envs",
            "2",
            "--levels",
            "test",
            "--per-level",
            "--out",
            str(out),
            "--gif",
            str(gif),
        ]
    )
    assert code == 0
    report = json.loads(out.read_text())
    assert report["episodes"] == 4 and report["levels"] == "test"
    assert report["navigation_efficiency_x1e-2"] == pytest.approx(
        100 * report["mean_total_reward"] / report["mean_episode_length"]
    )
    seeds = [int(s) for s in report["per_level"]]
    assert all(seed >= 20 for seed in seeds)  # unseen: above the 20 training levels
    assert sum(v["episodes"] for v in report["per_level"].values()) == 4
    assert gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a")
    stdout = capsys.readouterr().out
    assert "navigation efficiency" in stdout
    assert f"written: {out}" in stdout and f"written: {gif}" in stdout


@pytest.mark.slow
def test_a_trial_directory_is_evaluated_with_its_latest_checkpoint(
    tiny_checkpoint, tmp_path, capsys
):
    trial = tmp_path / "DVEPPO_procgen_00000"
    for number in (1, 3):
        shutil.copytree(tiny_checkpoint, trial / f"checkpoint_{number:06d}")
    (trial / "params.json").write_text("{}")
    argv = ["evaluate", str(trial), "--episodes", "1", "--num-envs", "1", "--levels", "train",
            "--out", str(tmp_path / "eval.json")]  # fmt: skip
    assert main(argv) == 0
    latest = trial / "checkpoint_000003"
    assert f"{trial}: using its latest checkpoint, {latest}" in capsys.readouterr().out
    assert json.loads((tmp_path / "eval.json").read_text())["checkpoint"] == str(latest)


@pytest.fixture
def ppo_checkpoint(ray_session, tmp_path):
    """A real checkpoint of RLlib's own PPO (not DVEPPO), trained one iteration on CartPole."""
    from ray.rllib.algorithms.ppo import PPOConfig

    algo = (
        PPOConfig()
        .environment("CartPole-v1")
        .env_runners(num_env_runners=0)
        .training(train_batch_size_per_learner=64, minibatch_size=32, num_epochs=1)
        .build_algo()
    )
    try:
        algo.train()
        path = algo.save_to_path(str(tmp_path / "ppo_checkpoint"))
    finally:
        algo.stop()
    # RLlib's PPO does not sign its checkpoints; this one is ours, so trusted: signed.
    from dve_rllib.checkpoint.manifest import write_manifest

    write_manifest(path)
    return path


@pytest.mark.slow
def test_a_checkpoint_of_another_algorithm_gets_rllibs_own_evaluation(
    ppo_checkpoint, tmp_path, capsys
):
    out = tmp_path / "eval.json"
    assert main(["evaluate", ppo_checkpoint, "--episodes", "3", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "(a PPO checkpoint) with RLlib's Algorithm.evaluate: 3 episodes" in stdout
    report = json.loads(out.read_text())
    assert report["algorithm"] == "PPO" and report["env"] == "CartPole-v1"
    assert report["num_episodes"] == 3
    assert report["episode_len_min"] <= report["episode_len_mean"] <= report["episode_len_max"]
    assert report["episode_return_mean"] == pytest.approx(report["episode_len_mean"])  # CartPole
    for name in ("num_episodes", "episode_return_mean", "episode_len_mean"):
        assert f"\n{name:<30}" in stdout
    # The DVEPPO-only options are refused, before anything is evaluated.
    assert main(["evaluate", ppo_checkpoint, "--per-level", "--levels", "train"]) == 2
    err = capsys.readouterr().err
    assert "a PPO checkpoint is evaluated by RLlib's Algorithm.evaluate" in err
    assert "levels, per_level only apply to DVEPPO checkpoints" in err
