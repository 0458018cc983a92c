"""Evaluating a checkpoint (``dve_rllib.analysis.evaluate``): the level sets, the refusals, and
episodes played by a real tiny checkpoint (slow). The command: tests/cli/test_cli_evaluate.py."""

from __future__ import annotations

import re

import pytest

from dve_rllib.analysis import AnalysisError
from dve_rllib.analysis.evaluate import evaluate_procgen
from dve_rllib.checkpoint.loading import CheckpointError
from dve_rllib.procgen.evaluate import level_env_config, play_procgen_episodes
from dve_rllib.rollouts import load_agent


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
    with pytest.raises(AnalysisError, match="no level is unseen"):
        level_env_config({"env_name": "coinrun", "num_levels": 0}, "test")
    with pytest.raises(AnalysisError, match=r"levels 'unseen'; allowed: \['train', 'test'\]"):
        level_env_config(train, "unseen")


def test_evaluate_procgen_refuses_bad_arguments_before_loading_anything(tmp_path):
    missing = tmp_path / "nope"
    cases = [
        ({"episodes": 0}, "episodes must be >= 1, got 0"),
        ({"num_envs": 0}, "num_envs must be >= 1, got 0"),
        ({"gif_episodes": 0}, "gif_episodes must be >= 1, got 0"),
        ({"out": tmp_path}, f"{tmp_path}: is a directory; give a file path"),
        ({"gif": tmp_path}, f"{tmp_path}: is a directory; give a file path"),
        ({}, f"{missing}: no such checkpoint"),
    ]
    for arguments, message in cases:
        with pytest.raises((AnalysisError, CheckpointError), match=re.escape(message)):
            evaluate_procgen(missing, **arguments)


@pytest.mark.slow
def test_played_episodes_are_complete_and_on_training_levels(tiny_checkpoint):
    agent = load_agent(tiny_checkpoint)
    assert agent.num_heads == 3
    records = play_procgen_episodes(
        agent, level_env_config(agent.env_config, "train"), 3, num_envs=2, seed=1
    )
    assert len(records) == 3
    for record in records:
        assert 0 <= record.level_seed < 20
        assert record.alpha.shape == (record.length, 3)
        assert record.alpha.sum(-1) == pytest.approx(1.0, abs=1e-5)
        assert record.latents.shape[0] == record.length == record.values.shape[0]
        assert record.length <= 1000  # procgen's coinrun time limit
