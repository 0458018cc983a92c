"""``rllib analyze true-values | clusters | aic``: the maths on synthetic data, the errors, and
end to end on a real tiny checkpoint (slow)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from sklearn.mixture import GaussianMixture

from dve_rllib.analysis import AnalysisError
from dve_rllib.analysis.rollouts import EpisodeRecord
from dve_rllib.analysis.value_clusters import (
    MIN_COMPONENT_SAMPLES,
    TRUE_VALUES_ARRAYS,
    choose_num_heads,
    discounted_returns,
    fine_tune_value_head,
    fit_mixtures,
    load_true_values,
    similar_states,
    single_level_env_config,
    training_level_seeds,
    value_targets,
)
from dve_rllib.cli.rllib import main

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def assert_png(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, path
    assert len(data) > 2000, path  # a rendered figure, not an empty canvas


def three_cluster_levels(seed: int, levels: int = 120, states: int = 30) -> np.ndarray:
    """[levels x states] values: each level follows one of 3 value functions, plus noise."""
    rng = np.random.default_rng(seed)
    value_functions = rng.normal(0.0, 3.0, (3, states))
    return value_functions[np.arange(levels) % 3] + rng.normal(0.0, 0.5, (levels, states))


def three_mode_samples(seed: int, count: int = 600) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.normal(mean, 1.0, count // 3) for mean in (-4.0, 0.0, 4.0)])


# --- GMM / AIC -------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_aic_chooses_three_heads_for_levels_from_three_value_functions(seed):
    selection = choose_num_heads(three_cluster_levels(seed), 6, seed=seed)
    assert selection.best.components == 3
    assert len(selection.aic_per_sample) == 6
    assert selection.aic_per_sample[2] == pytest.approx(selection.best.aic / 120)
    assert sorted(np.round(selection.best.weights * 120)) == [40, 40, 40]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_aic_chooses_three_components_for_1d_samples_of_a_three_mode_mixture(seed):
    best = fit_mixtures(three_mode_samples(seed), 6, seed=seed).best
    assert best.components == 3
    np.testing.assert_allclose(np.sort(best.means[:, 0]), [-4.0, 0.0, 4.0], atol=0.25)
    np.testing.assert_allclose(best.stds[:, 0], 1.0, atol=0.2)
    grid = np.linspace(-12, 12, 4001)
    assert np.trapz(best.density(grid), grid) == pytest.approx(1.0, abs=1e-3)


def test_aic_is_reported_in_the_samples_units_and_its_choice_is_scale_free():
    values = three_cluster_levels(0, levels=60, states=8)
    scales = np.linspace(0.01, 1000.0, 8)
    plain = choose_num_heads(values, 5)
    rescaled = choose_num_heads(values * scales - 7.0, 5)
    assert rescaled.best.components == plain.best.components
    shift = 2 * 60 * np.log(scales).sum()  # AIC = -2 log L + 2p; log L drops by N sum log scale
    np.testing.assert_allclose(np.array(rescaled.aic) - np.array(plain.aic), shift, rtol=1e-6)
    np.testing.assert_allclose(rescaled.best.means, plain.best.means * scales - 7.0, rtol=1e-6)


def test_one_component_aic_equals_sklearn_on_the_raw_samples():
    samples = np.random.default_rng(4).normal(3.0, 2.0, (200, 2))
    ours = fit_mixtures(samples, 1).fits[0]
    theirs = GaussianMixture(1, covariance_type="diag").fit(samples)
    assert ours.aic == pytest.approx(theirs.aic(samples), rel=1e-6)
    assert ours.bic == pytest.approx(theirs.bic(samples), rel=1e-6)
    assert ours.num_parameters == 4


def test_a_component_collapsing_onto_an_outlier_is_not_a_fit():
    samples = np.concatenate([np.random.default_rng(0).normal(0.0, 1.0, 40), [50.0]])
    raw = GaussianMixture(2, random_state=0).fit(samples[:, None])
    assert (raw.weights_ * len(samples)).min() < MIN_COMPONENT_SAMPLES  # what sklearn alone does
    selection = fit_mixtures(samples, 4)
    for fit in selection.fits:
        assert fit is None or (fit.weights * len(samples)).min() >= MIN_COMPONENT_SAMPLES
    assert selection.degenerate == [c for c, f in enumerate(selection.fits, 1) if f is None]


def test_constant_states_are_dropped_and_all_constant_samples_refused():
    values = three_cluster_levels(1, levels=30, states=5)
    values[:, 2] = 4.0
    selection = choose_num_heads(values, 3)
    assert selection.kept_dims.tolist() == [0, 1, 3, 4]
    with pytest.raises(AnalysisError, match="all 10 samples are identical"):
        fit_mixtures(np.full(10, 2.5), 2)
    with pytest.raises(
        AnalysisError, match="5 mixture components need 1 <= components <= samples; there are 4"
    ):
        fit_mixtures(np.arange(4.0), 5)


# --- similar states ---------------------------------------------------------------


def test_similar_states_are_the_nearest_from_other_episodes_beyond_the_duplicate_threshold():
    features = np.array([[0.0], [0.1], [0.0], [0.5], [2.0], [0.2], [3.0]])
    episodes = np.array([0, 0, 1, 1, 1, 2, 2])
    nearest, distances = similar_states(features, features[0], count=3, exclude=episodes == 0)
    assert nearest.tolist() == [5, 3, 4]  # index 2 is an exact copy (distance 0): a duplicate
    np.testing.assert_allclose(distances, [0.2, 0.5, 2.0])
    nearest, _ = similar_states(
        features, features[0], count=2, exclude=episodes == 0, min_distance=0.3
    )
    assert nearest.tolist() == [3, 4]
    with pytest.raises(
        AnalysisError, match=r"--neighbours 5: too few states: only 4 pool steps qualify"
    ):
        similar_states(features, features[0], count=5, exclude=episodes == 0)


# --- value targets, levels ------------------------------------------------------------


def record(rewards, values, solved) -> EpisodeRecord:
    length = len(rewards)
    zeros = np.zeros((length, 2), np.float32)
    return EpisodeRecord(
        level_seed=7,
        rewards=np.asarray(rewards, np.float32),
        alpha=zeros,
        mu=zeros,
        values=np.asarray(values, np.float32),
        latents=zeros,
        features=zeros,
        solved=solved,
    )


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
        match=r"--levels 21: too few levels: the agent trained on 20 levels \(seeds 100..119\)",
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

    from dve_rllib.models.rl_module import ActorCriticRLModule

    torch.manual_seed(0)
    module = ActorCriticRLModule(
        observation_space=gym.spaces.Box(0, 255, (64, 64, 3), np.uint8),
        action_space=gym.spaces.Discrete(15),
        model_config={
            "cnn_channels": (4, 8, 8),
            "cnn_out_dim": 32,
            "lstm_cell_size": 16,
            "value_head": "dve",
            "num_value_heads": 3,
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


# --- the true-values file and the commands on synthetic data --------------------------


def synthetic_true_values(
    path: Path, levels: int = 12, states: int = 30, pool: int = 300, **replace
) -> Path:
    """A valid true-values file: 3 value functions over the levels, a pool of 30 episodes."""
    rng = np.random.default_rng(0)
    state_ids = np.sort(rng.choice(pool, states, replace=False))
    pool_features = rng.normal(size=(pool, 8)).astype(np.float32)
    pool_critic = rng.normal(size=pool).astype(np.float32)
    arrays = {
        "true_values": three_cluster_levels(0, levels, states).astype(np.float32),
        "level_seeds": np.arange(levels, dtype=np.int64),
        "state_ids": state_ids,
        "critic_values": pool_critic[state_ids],
        "features": pool_features[state_ids],
        "state_frames": rng.integers(0, 256, (states, 64, 64, 3), dtype=np.uint8),
        "pool_features": pool_features,
        "pool_critic_values": pool_critic,
        "pool_level_seeds": np.arange(pool, dtype=np.int64) % levels,
        "pool_episode_ids": np.arange(pool, dtype=np.int64) // 10,
    }
    arrays.update(replace)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    np.savez(path, **arrays)
    return path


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


def test_aic_command_writes_the_curve_and_chooses_three_heads(tmp_path, capsys):
    path = synthetic_true_values(tmp_path / "tv.npz", levels=60, states=20)
    out = tmp_path / "aic"
    assert main(["analyze", "aic", str(path), "--max-components", "6", "--out", str(out)]) == 0
    report = json.loads((out / "aic.json").read_text())
    assert report["num_heads"] == 3
    assert report["components"] == [1, 2, 3, 4, 5, 6]
    assert len(report["aic"]) == len(report["aic_per_level"]) == len(report["bic"]) == 6
    assert report["aic_per_level"][2] == min(a for a in report["aic_per_level"] if a is not None)
    assert report["aic_per_level"][0] == pytest.approx(report["aic"][0] / 60)
    assert (report["levels"], report["states"], report["states_fit"]) == (60, 20, 20)
    assert sum(report["best_weights"]) == pytest.approx(1.0)
    assert_png(out / "aic.png")
    assert "N_b = argmin AIC = 3" in capsys.readouterr().out


def test_clusters_command_writes_one_row_per_state(tmp_path):
    path = synthetic_true_values(tmp_path / "tv.npz", levels=12)
    out = tmp_path / "clusters"
    code = main(
        [
            "analyze",
            "clusters",
            str(path),
            "--state",
            "3",
            "--state",
            "17",
            "--neighbours",
            "20",
            "--max-components",
            "4",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    report = json.loads((out / "clusters.json").read_text())
    assert [s["state"] for s in report["states"]] == [3, 17]
    data = load_true_values(path)
    for state in report["states"]:
        true = state["true_values"]
        assert true["samples"] == pytest.approx(data.true_values[:, state["state"]].tolist())
        assert len(true["gmm_means"]) == len(true["gmm_weights"]) == true["best_components"]
        assert sum(true["gmm_weights"]) == pytest.approx(1.0)
        assert set(true["aic_per_components"]) == {"1", "2", "3", "4"}
        similar = state["similar_states"]
        assert len(similar["pool_ids"]) == len(similar["critic_values"]) == 20
        own_episode = data["pool_episode_ids"][data["state_ids"][state["state"]]]
        assert own_episode not in data["pool_episode_ids"][similar["pool_ids"]]
        assert similar["critic_values"] == pytest.approx(
            data["pool_critic_values"][similar["pool_ids"]].tolist()
        )
    assert_png(out / "clusters.png")


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--state", "30"], r"--state 30: .*tv.npz has 30 states \(0..29\)"),
        (["--states", "31"], r"--states 31: too few states: .*tv.npz has 30"),
        (["--max-components", "13"], r"--max-components 13: too few levels: .* has 12 levels"),
        (
            ["--neighbours", "3", "--max-components", "4"],
            r"--neighbours 3 must be >= --max-components 4",
        ),
        (["--neighbours", "295"], r"--neighbours 295: too few states: only 290 pool steps qualify"),
        (["--neighbours", "0"], r"--neighbours must be >= 1, got 0"),
    ],
)
def test_clusters_command_refuses_requests_the_file_cannot_serve(tmp_path, capsys, argv, message):
    path = synthetic_true_values(tmp_path / "tv.npz")
    out = tmp_path / "out"
    assert main(["analyze", "clusters", str(path), *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rllib: error: ") and re.search(message, err), err
    assert not out.exists()


def test_bad_paths_exit_2_with_the_path_and_the_problem(tmp_path, capsys):
    path = synthetic_true_values(tmp_path / "tv.npz")
    a_file = tmp_path / "taken"
    a_file.write_text("")
    cases = [
        (
            ["aic", str(path), "--out", str(a_file)],
            f"--out {a_file}: is an existing file; give a directory",
        ),
        (["aic", str(path), "--out", str(a_file / "sub")], f"is inside {a_file}, an existing file"),
        (
            ["aic", str(tmp_path / "no.npz"), "--out", str(tmp_path / "o")],
            f"{tmp_path / 'no.npz'}: no such file",
        ),
        (
            ["aic", str(path), "--max-components", "13", "--out", str(tmp_path / "o")],
            "--max-components 13: too few levels: " + str(path) + " has 12 levels",
        ),
        (
            ["clusters", str(a_file), "--out", str(tmp_path / "o")],
            f"{a_file}: not a true-values file",
        ),
        (
            ["true-values", str(tmp_path / "nockpt"), "--out", str(tmp_path / "o")],
            f"{tmp_path / 'nockpt'}: no such checkpoint",
        ),
        (
            ["true-values", str(tmp_path), "--states", "0", "--out", str(tmp_path / "o")],
            "--states must be >= 1, got 0",
        ),
    ]
    for argv, message in cases:
        assert main(["analyze", *argv]) == 2, argv
        assert message in capsys.readouterr().err, argv
    assert not (tmp_path / "o").exists()


# --- end to end on a real checkpoint -----------------------------------------------------


@pytest.mark.slow
def test_true_values_then_clusters_then_aic_on_a_real_checkpoint(tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "true_values"
    argv = ["analyze", "true-values", tiny_checkpoint, "--levels", "6", "--states", "24",
            "--episodes-per-level", "2", "--steps", "30", "--num-envs", "2", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    data = load_true_values(out / "true_values.npz")
    assert data.true_values.shape == (6, 24)
    seeds = data["level_seeds"].tolist()
    assert len(set(seeds)) == 6 and all(
        0 <= s < 20 for s in seeds
    )  # the agent's 20 training levels
    state_levels = data["pool_level_seeds"][data["state_ids"]]
    assert set(state_levels.tolist()) == set(seeds)  # states drawn across all levels
    np.testing.assert_array_equal(
        data["critic_values"], data["pool_critic_values"][data["state_ids"]]
    )
    np.testing.assert_array_equal(data["features"], data["pool_features"][data["state_ids"]])
    assert data["state_frames"].shape == (24, 64, 64, 3) and data["state_frames"].dtype == np.uint8
    assert data["features"].shape[1] == 32  # the tiny module's CNN features
    summary = json.loads((out / "true_values.json").read_text())
    assert summary["shape"] == [6, 24] and summary["level_seeds"] == seeds
    assert summary["gamma"] == pytest.approx(0.99)  # RLlib's PPO default, not set by the fixture
    assert summary["num_heads"] == 3
    assert [level["level_seed"] for level in summary["per_level"]] == seeds
    assert sum(level["states_sampled"] for level in summary["per_level"]) == 24
    assert sum(level["steps"] for level in summary["per_level"]) == summary["pool_steps"]
    for level in summary["per_level"]:
        assert level["episodes"] == 2
        assert level["fine_tune_mse_after"] < level["fine_tune_mse_before"]
    assert_png(out / "true_values.png")

    clusters = tmp_path / "clusters"
    argv = ["analyze", "clusters", str(out / "true_values.npz"), "--states", "2",
            "--neighbours", "20", "--max-components", "3", "--out", str(clusters)]  # fmt: skip
    assert main(argv) == 0
    report = json.loads((clusters / "clusters.json").read_text())
    assert len(report["states"]) == 2
    for state in report["states"]:
        assert len(state["true_values"]["samples"]) == 6
        assert len(state["similar_states"]["critic_values"]) == 20
        assert 1 <= state["true_values"]["best_components"] <= 3
        assert sum(state["true_values"]["gmm_weights"]) == pytest.approx(1.0)
    assert_png(clusters / "clusters.png")

    aic = tmp_path / "aic"
    assert (
        main(
            [
                "analyze",
                "aic",
                str(out / "true_values.npz"),
                "--max-components",
                "6",
                "--out",
                str(aic),
            ]
        )
        == 0
    )
    report = json.loads((aic / "aic.json").read_text())
    assert report["components"] == [1, 2, 3, 4, 5, 6]
    fitted = [a for a in report["aic"] if a is not None]
    assert report["num_heads"] == report["components"][report["aic"].index(min(fitted))]
    # 6 levels cannot give C >= 3 components of >= 3 levels each.
    assert {3, 4, 5, 6} <= set(report["degenerate_components"])
    assert_png(aic / "aic.png")
    assert "N_b = argmin AIC" in capsys.readouterr().out


@pytest.mark.slow
def test_true_values_refuses_more_levels_or_states_than_the_agent_has(
    tiny_checkpoint, tmp_path, capsys
):
    out = tmp_path / "out"
    assert (
        main(["analyze", "true-values", tiny_checkpoint, "--levels", "21", "--out", str(out)]) == 2
    )
    assert (
        "--levels 21: too few levels: the agent trained on 20 levels (seeds 0..19)"
        in capsys.readouterr().err
    )
    argv = ["analyze", "true-values", tiny_checkpoint, "--levels", "1", "--states", "100000",
            "--episodes-per-level", "1", "--steps", "1", "--out", str(out)]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--states 100000: too few states: the 1 episodes have" in err and "lower --states" in err
    assert not out.exists()  # nothing written
