"""`rllib evaluate` on a real tiny checkpoint, and its errors."""

import json

import pytest

from dve_rllib.analysis.evaluate import level_env_config
from dve_rllib.analysis.rollouts import load_agent, play_episodes
from dve_rllib.cli.rllib import main


def test_level_env_config_splits_train_and_unseen_levels():
    train = {"env_name": "coinrun", "num_levels": 500, "start_level": 0, "num_envs": 4}
    assert level_env_config(train, "train") == {
        "env_name": "coinrun",
        "num_levels": 500,
        "start_level": 0,
        "level_split": "train",
    }
    assert level_env_config(train, "test")["level_split"] == "test"
    assert level_env_config({"env_name": "coinrun"}, "train") == {"env_name": "coinrun"}
    from dve_rllib.analysis import AnalysisError

    with pytest.raises(AnalysisError, match="no level is unseen"):
        level_env_config({"env_name": "coinrun", "num_levels": 0}, "test")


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
    assert "navigation efficiency" in capsys.readouterr().out


@pytest.mark.slow
def test_played_episodes_are_complete_and_on_training_levels(tiny_checkpoint):
    agent = load_agent(tiny_checkpoint)
    assert agent.num_heads == 3
    records = play_episodes(
        agent, level_env_config(agent.env_config, "train"), 3, num_envs=2, seed=1
    )
    assert len(records) == 3
    for record in records:
        assert 0 <= record.level_seed < 20
        assert record.alpha.shape == (record.length, 3)
        assert record.alpha.sum(-1) == pytest.approx(1.0, abs=1e-5)
        assert record.latents.shape[0] == record.length == record.values.shape[0]
        assert record.length <= 1000  # procgen's coinrun time limit


def test_missing_path_and_non_checkpoint_exit_2(tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "nope")]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["evaluate", str(tmp_path / "empty")]) == 2
    assert "not an RLlib algorithm checkpoint" in capsys.readouterr().err


@pytest.mark.slow
def test_checkpoint_of_the_wrong_kind_exits_2(ray_session, tmp_path, capsys):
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
    assert main(["evaluate", path, "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "wrong kind" in err and "PPO" in err
