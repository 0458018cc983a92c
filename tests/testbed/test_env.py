"""The multi-scene testbed: env semantics, and the exact values against hand and Monte-Carlo."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from dve_rllib import register_envs
from dve_rllib.testbed.env import (
    DEFAULT_TESTBED_CONFIG,
    MultiSceneTestbed,
    exact_values,
    markov_policy_fn,
    markov_values,
    optimal_return,
    resolve_testbed_config,
)

# 2 scenes with goals at both walls of a 3-cell corridor, start in the middle.
TINY = {"num_scenes": 2, "length": 3, "horizon": 2, "num_actions": 3}


def uniform_policy(num_actions: int):
    return lambda histories: np.full((len(histories), num_actions), 1.0 / num_actions)


def homing_policy(config: dict):
    """A non-uniform, history-dependent policy: 0.6 towards the goal named by the cue at t = 0.

    It reads the cue of the first observation, which later observations no
    longer carry, so it exercises the history (not only the current state).
    """
    spec = resolve_testbed_config(config)
    assert spec.num_actions == 3

    def policy(histories: np.ndarray) -> np.ndarray:
        scene = histories[:, 0, -spec.num_scenes :].argmax(-1)
        cell = histories[:, -1, : spec.length].argmax(-1)
        towards = np.sign(spec.goals[scene] - cell) + 1  # 0 left, 1 stay, 2 right
        probs = np.full((len(histories), 3), 0.2)
        probs[np.arange(len(histories)), towards] = 0.6
        return probs

    return policy


def rollouts(config: dict, policy_fn, scene: int, num_episodes: int, gamma: float, seed: int):
    """Runs ``num_episodes`` episodes in ``scene`` in lockstep; returns (G_0, actions)."""
    envs = [MultiSceneTestbed(config) for _ in range(num_episodes)]
    rng = np.random.default_rng(seed)
    obs = np.stack(
        [env.reset(seed=seed + i, options={"scene": scene})[0] for i, env in enumerate(envs)]
    )
    histories = obs[:, None, :]
    returns = np.zeros(num_episodes)
    actions = []
    spec = envs[0].testbed
    for t in range(spec.horizon):
        probs = policy_fn(histories)
        action = (probs.cumsum(-1) < rng.random((num_episodes, 1))).sum(-1)
        actions.append(action)
        steps = [env.step(int(a)) for env, a in zip(envs, action, strict=True)]
        returns += gamma**t * np.array([step[1] for step in steps])
        assert all(step[2] == (t + 1 == spec.horizon) and not step[3] for step in steps)
        histories = np.concatenate([histories, np.stack([s[0] for s in steps])[:, None]], axis=1)
    return returns, np.stack(actions, axis=1)


# --- the env -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "config", [{}, TINY, {"num_scenes": 4, "length": 7, "num_actions": 2, "cue_steps": 3}]
)
def test_passes_the_gymnasium_env_checker(config):
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*render.*")
        check_env(MultiSceneTestbed(config), skip_render_check=True)


def test_scene_is_uniform_and_named_in_every_info():
    env = MultiSceneTestbed({})
    counts = np.zeros(4)
    for seed in range(800):
        _, info = env.reset(seed=seed)
        scene = info["level_seed"]
        counts[scene] += 1
        for _ in range(env.testbed.horizon):
            *_, info = env.step(env.action_space.sample())
            assert info["level_seed"] == scene
    # Binomial(800, 1/4): sd = 12.2.
    assert np.all(np.abs(counts - 200) < 50), counts


def test_reset_with_a_seed_is_deterministic():
    env = MultiSceneTestbed({})
    scenes = [env.reset(seed=s)[1]["level_seed"] for s in range(20)]
    assert scenes == [env.reset(seed=s)[1]["level_seed"] for s in range(20)]
    assert len(set(scenes)) == 4


def test_observations_identical_across_scenes_after_the_cue_while_rewards_differ():
    config = {"num_scenes": 4, "length": 5, "horizon": 8, "cue_steps": 2}
    actions = [0, 0, 0, 0, 2, 2, 2, 2]
    per_scene = []
    for scene in range(4):
        env = MultiSceneTestbed(config)
        obs, _ = env.reset(seed=0, options={"scene": scene})
        steps = [env.step(a) for a in actions]
        per_scene.append(([obs] + [s[0] for s in steps], [s[1] for s in steps]))
    for t in range(len(actions) + 1):
        distinct = {per_scene[m][0][t].tobytes() for m in range(4)}
        assert len(distinct) == (4 if t < 2 else 1), t
    # Cells 1, 0, 0, 0, 1, 2, 3, 4: three steps on the left wall, one on the
    # right; goals left, right, left, right with payoffs 1, 1, 1/2, 1/2.
    assert [sum(r) for _, r in per_scene] == [3.0, 1.0, 1.5, 0.5]


def test_episode_ends_by_termination_at_the_horizon_and_refuses_further_steps():
    env = MultiSceneTestbed({"horizon": 3})
    env.reset(seed=1)
    dones = [env.step(1)[2:4] for _ in range(3)]
    assert dones == [(False, False), (False, False), (True, False)]
    with pytest.raises(RuntimeError, match="reset"):
        env.step(1)


@pytest.mark.parametrize(
    ("config", "key"),
    [
        ({"num_scenes": 1}, "num_scenes"),
        ({"num_scenes": 9}, "num_scenes"),
        ({"num_scenes": 2.0}, "num_scenes"),
        ({"length": 2}, "length"),
        ({"length": 6}, "length"),  # no middle cell
        ({"horizon": 0}, "horizon"),
        ({"horizon": 13}, "horizon"),
        ({"num_actions": 4}, "num_actions"),
        ({"num_actions": True}, "num_actions"),
        ({"cue_steps": 0}, "cue_steps"),
        ({"cue_steps": 9}, "cue_steps"),  # longer than the horizon (8)
        ({"goal": 3}, "goal"),
        ({"reward_scale": 0}, "reward_scale"),
        ({"reward_scale": float("inf")}, "reward_scale"),
        ({"reward_scale": "3"}, "reward_scale"),
    ],
)
def test_bad_config_raises_value_error_naming_the_key_and_what_is_allowed(config, key):
    with pytest.raises(ValueError, match=rf"'{key}'.*allowed") as err:
        MultiSceneTestbed(config)
    if key == "goal":
        for allowed in DEFAULT_TESTBED_CONFIG:
            assert allowed in str(err.value)


def test_bad_reset_scene_and_action_raise():
    env = MultiSceneTestbed({})
    with pytest.raises(ValueError, match="'scene'"):
        env.reset(options={"scene": 4})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(3)


def test_registered_as_dve_testbed_the_way_rllib_builds_it():
    from ray.rllib.env.env_context import EnvContext
    from ray.tune.registry import ENV_CREATOR, _global_registry

    register_envs()
    creator = _global_registry.get(ENV_CREATOR, "dve_testbed")
    env = creator(EnvContext({"num_scenes": 6, "length": 7}, worker_index=0))
    assert isinstance(env, MultiSceneTestbed)
    assert env.testbed.num_scenes == 6
    assert env.observation_space.shape == (7 + 9 + 6,)


# --- the history tree and exact values ---------------------------------------------


def test_tree_holds_the_env_observations_and_rewards_of_every_action_sequence():
    config = {"num_scenes": 3, "length": 5, "horizon": 4, "num_actions": 3, "cue_steps": 2}
    exact = exact_values(config, uniform_policy(3), gamma=1.0)
    for scene, actions in itertools.product(range(3), itertools.product(range(3), repeat=4)):
        env = MultiSceneTestbed(config)
        obs, _ = env.reset(options={"scene": scene})
        node = 0
        for t, action in enumerate(actions):
            np.testing.assert_array_equal(exact.histories[t][scene, node, -1], obs)
            obs, reward, *_ = env.step(action)
            assert exact.rewards[t][scene, node, action] == reward
            assert exact.cells[t][scene, node] == int(
                exact.histories[t][scene, node, -1, :5].argmax()
            )
            node = node * 3 + action


def test_hand_computed_values_of_a_two_step_corridor():
    # Uniform over (left, stay, right), gamma 1. Scene 0 (goal cell 0), from
    # cell 1: after one step at cell 0 / 1 / 2 the last step earns 2/3, 1/3, 0;
    # the root earns 1/3 * (1 + 2/3) + 1/3 * 1/3 = 2/3. Scene 1 mirrors it.
    exact = exact_values(TINY, uniform_policy(3), gamma=1.0)
    np.testing.assert_allclose(exact.values[0], [[2 / 3], [2 / 3]])
    np.testing.assert_allclose(exact.values[1], [[2 / 3, 1 / 3, 0], [0, 1 / 3, 2 / 3]])
    np.testing.assert_allclose(exact.reach[1], np.full((2, 3), 1 / 6))
    assert exact.expected_return() == pytest.approx(2 / 3)
    # gamma 1/2 halves the second step: 1/3 * (1 + 1/3) + 1/3 * 1/6 = 1/2.
    assert exact_values(TINY, uniform_policy(3), gamma=0.5).expected_return() == pytest.approx(0.5)


def test_hand_computed_values_of_a_deterministic_policy():
    # Always "left": scene 0 (goal 0) pays at both steps, scene 1 (goal 2) never.
    config = {**TINY, "horizon": 3}
    exact = exact_values(config, lambda h: np.tile([1.0, 0.0, 0.0], (len(h), 1)), gamma=0.9)
    assert exact.values[0][0, 0] == pytest.approx(1 + 0.9 + 0.81)
    assert exact.values[0][1, 0] == 0.0
    assert exact.reach[2][0, 0] == pytest.approx(0.5)  # node (left, left), scene 0
    assert exact.reach[2][0].sum() == pytest.approx(0.5)


@pytest.mark.parametrize("policy_name", ["uniform", "homing"])
def test_exact_values_match_monte_carlo_rollouts_of_the_env(policy_name):
    config = {"num_scenes": 3, "length": 5, "horizon": 6, "num_actions": 3}
    policy = uniform_policy(3) if policy_name == "uniform" else homing_policy(config)
    gamma, n = 0.9, 2000
    exact = exact_values(config, policy, gamma)
    for scene in range(3):
        returns, actions = rollouts(config, policy, scene, n, gamma, seed=10 * scene + 1)
        std_err = returns.std(ddof=1) / np.sqrt(n)
        assert abs(returns.mean() - exact.values[0][scene, 0]) < 4 * std_err + 1e-9
        # On-policy probabilities of the 9 depth-2 nodes (reach is joint with
        # P(M) = 1/3): empirical frequencies within 4 binomial standard errors.
        node = actions[:, 0] * 3 + actions[:, 1]
        freq = np.bincount(node, minlength=9) / n
        p = exact.reach[2][scene] * 3
        assert np.all(np.abs(freq - p) < 4 * np.sqrt(p * (1 - p) / n) + 1e-9)


def test_homing_beats_uniform_and_optimal_return_bounds_both():
    config = {"num_scenes": 3, "length": 5, "horizon": 6, "num_actions": 3}
    uniform = exact_values(config, uniform_policy(3), 0.9).expected_return()
    homing = exact_values(config, homing_policy(config), 0.9).expected_return()
    assert uniform < homing < optimal_return(config, 0.9)


def test_optimal_return_by_hand():
    # Defaults: start 2, walls 0 and 4, 8 steps: the goal is reached at step 2
    # and held for 7 rewards, of payoffs 1, 1, 1/2, 1/2.
    assert optimal_return({}, 1.0) == pytest.approx((7 + 7 + 3.5 + 3.5) / 4)
    # Without "stay", pushing against the wall holds it just as well.
    config = {"num_scenes": 3, "length": 5, "horizon": 4, "num_actions": 2}
    assert optimal_return(config, 1.0) == pytest.approx((3 + 3 + 1.5) / 3)
    assert optimal_return(config, 0.5) == pytest.approx((0.875 + 0.875 + 0.4375) / 3)


def test_reward_scale_multiplies_rewards_and_exact_values():
    # Scaled by 3, the defaults' optimal return (5.25 undiscounted) passes 10.
    assert optimal_return({"reward_scale": 3.0}, 1.0) == pytest.approx(3 * 5.25)
    base = exact_values(TINY, uniform_policy(3), 0.9)
    scaled = exact_values({**TINY, "reward_scale": 2.5}, uniform_policy(3), 0.9)
    assert scaled.expected_return() == pytest.approx(2.5 * base.expected_return())
    env = MultiSceneTestbed({**TINY, "reward_scale": 2.5})
    env.reset(seed=0, options={"scene": 0})
    _, reward, *_ = env.step(0)  # left: onto scene 0's goal
    assert reward == 2.5


def test_tree_and_state_space_agree_for_a_markov_policy_table():
    config = {"num_scenes": 4, "length": 7, "horizon": 5, "num_actions": 3, "cue_steps": 2}
    rng = np.random.default_rng(3)
    table = rng.dirichlet(np.ones(3), size=(5, 7))
    tree = exact_values(config, markov_policy_fn(config, table), gamma=0.8)
    states = markov_values(config, table, gamma=0.8)  # [H + 1, L, S]
    for t in range(5):
        expected = states[t][tree.cells[t], np.arange(4)[:, None]]
        np.testing.assert_allclose(tree.values[t], expected, rtol=1e-12)
    assert np.all(states[5] == 0)


def test_sampled_episodes_follow_the_on_policy_distribution():
    config = {"num_scenes": 3, "length": 5, "horizon": 6, "num_actions": 3}
    exact = exact_values(config, homing_policy(config), gamma=0.9)
    n = 20_000
    episodes = exact.sample_episodes(n, np.random.default_rng(0))
    returns = episodes.returns(0.9)
    std_err = returns[:, 0].std(ddof=1) / np.sqrt(n)
    assert abs(returns[:, 0].mean() - exact.expected_return()) < 4 * std_err
    # The mean return-to-go at every step is the on-policy mean of V at that depth.
    for t in range(6):
        expected = (exact.reach[t] * exact.values[t]).sum()
        assert abs(returns[:, t].mean() - expected) < 4 * returns[:, t].std() / np.sqrt(n)
    freq = np.zeros((3, 9))
    np.add.at(freq, (episodes.scenes, episodes.nodes[:, 2]), 1 / n)
    p = exact.reach[2]
    assert np.all(np.abs(freq - p) < 4 * np.sqrt(p * (1 - p) / n) + 1e-9)
    np.testing.assert_array_equal(
        episodes.observations[:, 3], exact.histories[3][episodes.scenes, episodes.nodes[:, 3], -1]
    )
    np.testing.assert_array_equal(
        episodes.node_values(exact.values)[:, 0], exact.values[0][episodes.scenes, 0]
    )


def test_bad_policy_outputs_and_tables_raise():
    with pytest.raises(ValueError, match="shape"):
        exact_values({}, lambda h: np.ones((len(h), 2)) / 2, 0.9)
    with pytest.raises(ValueError, match="probability"):
        exact_values({}, lambda h: np.ones((len(h), 3)), 0.9)
    with pytest.raises(ValueError, match="gamma"):
        exact_values({}, uniform_policy(3), 1.5)
    with pytest.raises(ValueError, match="shape"):
        markov_values({}, np.ones((8, 5, 2)) / 2, 0.9)
