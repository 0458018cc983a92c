"""The testbed study's measurements on cases with known answers, and one short real study."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import torch
from ray.rllib.core.columns import Columns

from dve_rllib.models.spec import ActorCriticRLModuleSpec
from dve_rllib.testbed.env import (
    MultiSceneTestbed,
    exact_values,
    optimal_return,
    resolve_testbed_config,
)
from dve_rllib.testbed.study import (
    METRICS,
    critic_outputs,
    evaluate_agent,
    module_log_prob_fn,
    module_policy_fn,
    observation_only_error,
    on_policy_mean,
    pg_gradient_variance,
    run_study,
    study_dve_options,
    summary_table,
    train_and_measure,
    value_prediction_error,
)

# 2 scenes with goals at both walls of a 3-cell corridor, start in the middle.
TINY = {"num_scenes": 2, "length": 3, "horizon": 2, "num_actions": 3}
STUDY_MODEL = {"encoder": "mlp", "mlp_hiddens": (32,), "lstm_cell_size": 32, "max_seq_len": 9}


def uniform(num_actions: int):
    return lambda histories: np.full((len(histories), num_actions), 1.0 / num_actions)


def make_module(env_config: dict, value_head: str = "dve", num_value_heads: int = 3):
    torch.manual_seed(0)
    env = MultiSceneTestbed(env_config)
    return ActorCriticRLModuleSpec(
        observation_space=env.observation_space,
        action_space=env.action_space,
        model_config={
            **STUDY_MODEL,
            "dve_value_head": value_head,
            "dve_num_heads": num_value_heads,
        },
    ).build()


# --- epsilon ---------------------------------------------------------------------------


def test_a_critic_equal_to_the_true_values_has_zero_error():
    exact = exact_values({}, uniform(3), 0.99)
    assert value_prediction_error(exact, exact.values) == 0.0


def test_a_constant_critic_errs_by_the_on_policy_variance_of_v():
    # TINY, uniform policy, gamma 1 (values in tests/testbed/test_env.py): the
    # two roots (V = 2/3) carry weight 1/4 each, the six depth-1 nodes (V = 2/3,
    # 1/3, 0 per scene) 1/12 each. E[V] = 1/2, E[V^2] = 17/54, Var = 7/108.
    exact = exact_values(TINY, uniform(3), 1.0)
    assert on_policy_mean(exact, exact.values) == pytest.approx(1 / 2)
    for c, expected in ((0.5, 7 / 108), (0.0, 17 / 54)):
        constant = [np.full_like(v, c) for v in exact.values]
        assert value_prediction_error(exact, constant) == pytest.approx(expected)


def test_the_best_observation_only_critic_errs_where_scenes_share_an_observation():
    # After the cue, cells 0 and 2 hold V = 2/3 in one scene and 0 in the other
    # (variance 1/9, weight 1/6 each); cell 1 holds 1/3 in both.
    exact = exact_values(TINY, uniform(3), 1.0)
    assert observation_only_error(exact) == pytest.approx(1 / 27)
    # A cue that stays visible for the whole episode leaves nothing ambiguous.
    assert observation_only_error(exact_values({**TINY, "cue_steps": 2}, uniform(3), 1.0)) == 0.0


def test_the_ambiguity_survives_the_optimal_policy():
    # Defaults (gamma 1), the agent walks straight to its goal wall and stays:
    # scenes 0 and 2 (and 1 and 3) then show the same observations, at values
    # 8 - t and (8 - t) / 2. Each pair weighs 1/2 of a step's 1/8, with
    # variance ((8 - t) / 4)^2, so the error is (1/8) sum_{k=1..7} k^2 / 16.
    spec = resolve_testbed_config({})

    def optimal(histories: np.ndarray) -> np.ndarray:
        scene = histories[:, 0, -spec.num_scenes :].argmax(-1)
        cell = histories[:, -1, : spec.length].argmax(-1)
        return np.eye(3)[np.sign(spec.goals[scene] - cell) + 1]

    exact = exact_values({}, optimal, 1.0)
    assert exact.expected_return() == pytest.approx(optimal_return({}, 1.0))
    assert observation_only_error(exact) == pytest.approx(140 / 128)


# --- policy-gradient variance --------------------------------------------------------


def test_pg_variance_of_a_tabular_softmax_policy_matches_the_hand_computed_value():
    # One step, (left, right), goals at both walls, pi = softmax(0) = (1/2, 1/2).
    # Per step the gradient w.r.t. the logits is g = (e_a - pi)(G - b).
    # No baseline: g = +-(1/2, -1/2) when the step hits the goal (prob 1/2), else
    # 0: trace Var(g) = 1/4. Exact baseline V = 1/2: |G - b| = 1/2 always, so
    # |g_i| = 1/4: trace Var(g) = 1/8. A minibatch of K episodes divides by K.
    config = {"num_scenes": 2, "length": 3, "horizon": 1, "num_actions": 2}
    exact = exact_values(config, uniform(2), 0.9)
    logits = torch.zeros(2, requires_grad=True)

    def log_prob(observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return torch.log_softmax(logits, -1)[actions]

    variances = pg_gradient_variance(
        exact,
        log_prob,
        [logits],
        {"exact": exact.values, "none": [np.zeros_like(v) for v in exact.values]},
        num_minibatches=3000,
        episodes_per_minibatch=4,
        rng=np.random.default_rng(0),
    )
    # The estimates' relative sd at 3000 minibatches is about 2.5% (measured over seeds).
    assert variances["none"] == pytest.approx(1 / 4 / 4, rel=0.1)
    assert variances["exact"] == pytest.approx(1 / 8 / 4, rel=0.1)


def test_pg_variance_needs_two_minibatches():
    exact = exact_values(TINY, uniform(3), 1.0)
    with pytest.raises(ValueError, match="num_minibatches"):
        pg_gradient_variance(
            exact, None, [], {}, num_minibatches=1, episodes_per_minibatch=1, rng=None
        )


# --- the RLModule adapters -------------------------------------------------------------


def test_module_policy_and_critic_read_each_history_from_the_episode_start():
    env_config = {"horizon": 4}
    module = make_module(env_config)
    exact = exact_values(env_config, module_policy_fn(module), 0.99)
    v_hat, delta = critic_outputs(module, exact)
    # One forward pass over whole episodes gives the same numbers at every prefix.
    episodes = exact.sample_episodes(5, np.random.default_rng(1))
    zeros = torch.zeros(5, 32)
    batch = {
        Columns.OBS: torch.as_tensor(episodes.observations),
        Columns.STATE_IN: {"h": zeros, "c": zeros},
    }
    with torch.no_grad():
        logits = module.forward_inference(batch)[Columns.ACTION_DIST_INPUTS]
        values = module.compute_values(batch)
    np.testing.assert_allclose(
        episodes.node_values([p[..., 0] for p in exact.policy]),
        torch.softmax(logits, -1)[..., 0].numpy(),
        rtol=1e-5,
    )
    np.testing.assert_allclose(episodes.node_values(v_hat), values.numpy(), rtol=1e-5, atol=1e-6)
    assert all(np.all((d >= 1 / 3 - 1e-6) & (d <= 1 + 1e-6)) for d in delta)
    # The log-probabilities used for the gradients are the same policy's.
    log_prob = module_log_prob_fn(module)(batch[Columns.OBS], torch.as_tensor(episodes.actions))
    np.testing.assert_allclose(
        log_prob.detach().exp().numpy(),
        np.take_along_axis(
            np.stack(
                [p[episodes.scenes, episodes.nodes[:, t]] for t, p in enumerate(exact.policy)], 1
            ),
            episodes.actions[..., None],
            -1,
        )[..., 0],
        rtol=1e-5,
    )


def test_evaluate_agent_on_an_untrained_scalar_critic():
    env_config = {"horizon": 4}
    module = make_module(env_config, value_head="scalar")
    metrics = evaluate_agent(module, env_config, 0.99, num_minibatches=64, episodes_per_minibatch=8)
    assert set(metrics) == set(METRICS)
    assert metrics["confusion"] == pytest.approx(1.0)  # one head: alpha = 1
    exact = exact_values(env_config, module_policy_fn(module), 0.99)
    assert metrics["expected_return"] == pytest.approx(exact.expected_return())
    # An untrained critic (about 0) knows less than the best critic of the
    # current observation; the exact baseline reduces the variance of the
    # baseline-free estimate, and more than the untrained critic does.
    assert metrics["epsilon"] > metrics["epsilon_obs_only"] > 0
    assert metrics["pg_variance_exact"] < metrics["pg_variance"]
    assert metrics["pg_variance_exact"] < metrics["pg_variance_none"]


# --- the study's plumbing ---------------------------------------------------------------


def test_variants_map_to_the_dve_options():
    assert study_dve_options("ppo", 3) == {"dve_value_head": "scalar", "dve_cc_schedule": "off"}
    assert study_dve_options("dve", 4) == {
        "dve_value_head": "dve",
        "dve_num_heads": 4,
        "dve_cc_schedule": "off",
    }
    assert study_dve_options("sparse_dve", 3) == {
        "dve_value_head": "dve",
        "dve_num_heads": 3,
        "dve_cc_schedule": "always",
        "dve_k1": 0.1,
        "dve_k2": 1.0,
    }
    with pytest.raises(ValueError, match="'a2c'"):
        study_dve_options("a2c", 3)


def test_run_study_rejects_bad_input_before_starting_anything():
    with pytest.raises(ValueError, match="unknown variant"):
        run_study(["ppo", "a2c"], [0], 1)
    with pytest.raises(ValueError, match="'horizon'"):
        run_study(["ppo"], [0], 1, env_config={"horizon": 40})


def test_summary_table_shows_mean_and_std_over_seeds_per_variant_and_checkpoint():
    rows = [
        {"variant": "ppo", "seed": s, "iteration": it, **{m: float(s) * it for m in METRICS}}
        for s in (1, 2, 3)
        for it in (20, 10)
    ] + [{"variant": "dve", "seed": 0, "iteration": 10, **{m: 0.5 for m in METRICS}}]
    table = summary_table(pd.DataFrame(rows)).splitlines()
    assert table[0] == "| variant | iteration | seeds | " + " | ".join(METRICS) + " |"
    assert table[2] == "| ppo | 10 | 3 | " + " | ".join(["20 ± 10"] * len(METRICS)) + " |"
    assert table[3] == "| ppo | 20 | 3 | " + " | ".join(["40 ± 20"] * len(METRICS)) + " |"
    assert table[4] == "| dve | 10 | 1 | " + " | ".join(["0.5"] * len(METRICS)) + " |"
    assert len(table) == 5


@pytest.mark.slow
def test_short_study_trains_real_agents_and_measures_them(ray_session):
    import ray

    env_config = {"horizon": 6}
    df = run_study(
        ["ppo", "sparse_dve"],
        [0],
        train_iterations=2,
        eval_every=1,
        env_config=env_config,
        num_minibatches=8,
        episodes_per_minibatch=4,
    )
    assert ray.is_initialized()  # the caller's cluster is left as it was
    assert list(df["variant"]) == ["ppo", "ppo", "sparse_dve", "sparse_dve"]
    assert list(df["iteration"]) == [1, 2, 1, 2]
    assert list(df["env_steps"]) == [512, 1024, 512, 1024]
    for metric in METRICS:
        assert all(math.isfinite(v) for v in df[metric]), metric
    confusion = df["confusion"].to_numpy()
    np.testing.assert_allclose(confusion[:2], 1.0)  # scalar critic: one head
    assert np.all((confusion[2:] >= 1 / 4 - 1e-6) & (confusion[2:] < 1.0))  # N_b = 4
    assert (df["epsilon"] > 0).all() and (df["pg_variance_none"] > df["pg_variance_exact"]).all()
    # The agent learns between the checkpoints, and measuring does not change
    # its training: without the first checkpoint the second is the same.
    assert df.loc[0, "epsilon"] != df.loc[1, "epsilon"]
    (last,) = train_and_measure(
        "ppo", 0, 2, env_config=env_config, num_minibatches=8, episodes_per_minibatch=4
    )
    for metric in METRICS:
        assert last[metric] == pytest.approx(df.loc[1, metric], rel=1e-6), metric
    assert summary_table(df).count("\n") == 5
    assert (df["value_scale"] == 1.0).all()  # no reward normalisation by default
    # With reward normalisation the critic's values are converted back to rewards
    # with the normaliser's scale.
    (normalised,) = train_and_measure(
        "ppo",
        0,
        1,
        env_config=env_config,
        training={"reward_normalization": True},
        num_minibatches=4,
        episodes_per_minibatch=4,
    )
    assert normalised["value_scale"] > 0 and normalised["value_scale"] != 1.0
    assert math.isfinite(normalised["epsilon"])
