"""True per-level values (``dve_rllib.analysis.true_values``): targets, levels, the head's
fine-tuning, the file format, and the refusals on a real tiny checkpoint (slow)."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from dve_rllib.analysis import AnalysisError
from dve_rllib.analysis.true_values import (
    TRUE_VALUES_ARRAYS,
    discounted_returns,
    estimate_true_values,
    fine_tune_value_head,
    load_true_values,
    single_level_env_config,
    training_level_seeds,
    value_targets,
)
from dve_rllib.checkpoint.loading import CheckpointError
from tests.analysis.synthetic import episode_record as record
from tests.analysis.synthetic import synthetic_true_values


def test_discounted_returns_bootstrap_only_truncated_episodes():
    np.testing.assert_allclose(discounted_returns(np.array([1.0, 0.0, 2.0]), 0.5), [1.5, 1.0, 2.0])
    np.testing.assert_allclose(
        discounted_returns(np.array([0.0, 1.0]), 0.5, bootstrap=4.0), [1.5, 3.0]
    )
    # 3 steps = the time limit, unsolved: truncated, bootstrapped from V of the last step (8).
    np.testing.assert_allclose(
        value_targets(record([0, 0, 1], [0, 0, 8], False), 0.5, 3), [1.25, 2.5, 5.0]
    )
    # Solved on its last allowed step, or ended before the limit: terminated.
    np.testing.assert_allclose(
        value_targets(record([0, 0, 1], [0, 0, 8], True), 0.5, 3), [0.25, 0.5, 1.0]
    )
    np.testing.assert_allclose(value_targets(record([0, 1], [0, 8], False), 0.5, 3), [0.5, 1.0])


def test_levels_are_distinct_training_seeds_and_too_many_are_refused():
    config = {"env_name": "coinrun", "num_levels": 20, "start_level": 100}
    seeds = training_level_seeds(config, 5, np.random.default_rng(0))
    assert len(set(seeds)) == 5 and all(100 <= s < 120 for s in seeds) and seeds == sorted(seeds)
    assert len(training_level_seeds({"env_name": "coinrun"}, 3, np.random.default_rng(0))) == 3
    with pytest.raises(
        AnalysisError,
        match=r"levels 21: too few levels: the agent trained on 20 levels \(seeds 100..119\)",
    ):
        training_level_seeds(config, 21, np.random.default_rng(0))
    train = {
        "env_name": "coinrun",
        "num_levels": 20,
        "level_split": "train",
        "num_envs": 4,
        "distribution_mode": "easy",
    }
    assert single_level_env_config(train, 13) == {
        "env_name": "coinrun",
        "distribution_mode": "easy",
        "num_levels": 1,
        "start_level": 13,
    }


# --- fine-tuning the critic head ---------------------------------------------------


def test_fine_tuning_changes_only_a_copy_of_the_critic_head_and_lowers_its_loss():
    import gymnasium as gym

    from dve_rllib.procgen.module import ProcGenRLModule

    torch.manual_seed(0)
    module = ProcGenRLModule(
        observation_space=gym.spaces.Box(0, 255, (64, 64, 3), np.uint8),
        action_space=gym.spaces.Discrete(15),
        model_config={
            "cnn_channels": (4, 8, 8),
            "cnn_out_dim": 32,
            "lstm_cell_size": 16,
            "dve_value_head": "dve",
            "dve_num_heads": 3,
        },
    )
    original = {name: p.detach().clone() for name, p in module.named_parameters()}
    generator = torch.Generator().manual_seed(1)
    latent = torch.rand(256, 16, generator=generator) * 2 - 1
    embeddings = {"features": torch.rand(256, 32, generator=generator), "latent": latent}
    targets = 3.0 * latent[:, 0] - 2.0 * latent[:, 5] + 1.0  # a regression the head can fit

    tuned, before, after = fine_tune_value_head(module, embeddings, targets, steps=300, lr=0.03)

    assert after < 0.05 * before
    with torch.no_grad():
        mse = torch.mean((tuned.compute_values({}, embeddings=embeddings) - targets) ** 2)
    assert float(mse) == pytest.approx(after, rel=1e-5)
    for name, parameter in module.named_parameters():  # the trained agent is untouched
        torch.testing.assert_close(parameter, original[name], rtol=0, atol=0)
    changed = set()
    for name, parameter in tuned.named_parameters():
        if torch.equal(parameter, original[name]):
            continue
        changed.add(name)
    assert changed == {name for name in original if name.startswith("_value_head.")}
    assert {"_value_head.mu.weight", "_value_head.alpha_logits.weight"} <= changed


def test_load_true_values_names_what_is_wrong(tmp_path):
    with pytest.raises(AnalysisError, match=r"nope.npz: no such file"):
        load_true_values(tmp_path / "nope.npz")
    with pytest.raises(AnalysisError, match=r"is a directory, not a true-values .npz file"):
        load_true_values(tmp_path)
    text = tmp_path / "notes.npz"
    text.write_text("not an archive")
    with pytest.raises(
        AnalysisError, match=r"notes.npz: not a true-values file \(not a NumPy .npz archive"
    ):
        load_true_values(text)
    partial = synthetic_true_values(tmp_path / "partial.npz", features=None, pool_episode_ids=None)
    with pytest.raises(
        AnalysisError,
        match=r"partial.npz: not a true-values file: missing arrays features, pool_episode_ids",
    ):
        load_true_values(partial)
    skewed = synthetic_true_values(tmp_path / "skewed.npz", critic_values=np.zeros(29, np.float32))
    with pytest.raises(
        AnalysisError,
        match=r"inconsistent arrays: true_values is 12 levels x 30 states .* critic_values has 29",
    ):
        load_true_values(skewed)
    assert set(load_true_values(synthetic_true_values(tmp_path / "ok.npz")).arrays) == set(
        TRUE_VALUES_ARRAYS
    )


@pytest.mark.slow
def test_true_values_refuses_more_levels_or_states_than_the_agent_has(tiny_checkpoint, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(
        AnalysisError,
        match=r"levels 21: too few levels: the agent trained on 20 levels \(seeds 0..19\)",
    ):
        estimate_true_values(tiny_checkpoint, out, levels=21)
    with pytest.raises(AnalysisError) as error:
        estimate_true_values(
            tiny_checkpoint, out, levels=1, states=100000, episodes_per_level=1, steps=1
        )
    message = str(error.value)
    assert "states 100000: too few states: the 1 episodes have" in message
    assert "lower states" in message
    assert not out.exists()  # nothing written


def test_true_values_refuses_bad_arguments_before_loading_anything(tmp_path):
    a_file = tmp_path / "taken"
    a_file.write_text("")
    cases = [
        ({"states": 0}, "states must be >= 1, got 0"),
        ({"lr": 0.0}, "lr must be > 0, got 0.0"),
        ({"out": a_file}, f"{a_file}: output path is an existing file; give a directory"),
        ({}, f"{tmp_path / 'nockpt'}: no such checkpoint"),
    ]
    for arguments, message in cases:
        arguments = {"out": tmp_path / "o", **arguments}
        with pytest.raises((AnalysisError, CheckpointError), match=re.escape(message)):
            estimate_true_values(tmp_path / "nockpt", **arguments)
    assert not (tmp_path / "o").exists()
