"""A tiny multi-scene testbed with exact, history-dependent ground-truth values V(h, M).

``MultiSceneTestbed`` is a corridor whose scenes differ only in their rewards and
are named by a cue in the first steps; :func:`exact_values` evaluates any
history-dependent policy over the tree of histories, :func:`markov_values` a
Markov one on the (time, cell) states. docs/testbed.md gives the design.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from dve_rllib.options import is_int, is_number, resolve_options

DEFAULT_TESTBED_CONFIG: Mapping[str, int | float] = {
    "num_scenes": 4,
    "length": 5,
    "horizon": 8,
    "num_actions": 3,
    "cue_steps": 1,
    # Multiplies every reward: returns of 10 and more (as in ProcGen) at 3.
    "reward_scale": 1.0,
}
MAX_HORIZON = 12
MAX_SCENES = 8
# Cell moves per action: 2 actions = (left, right), 3 = (left, stay, right).
MOVES: Mapping[int, tuple[int, ...]] = {2: (-1, 1), 3: (-1, 0, 1)}

# histories [B, t + 1, obs_dim] -> probabilities of the next action [B, num_actions].
PolicyFn = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class TestbedSpec:
    """A validated testbed configuration and the quantities derived from it."""

    num_scenes: int
    length: int
    horizon: int
    num_actions: int
    cue_steps: int
    reward_scale: float = 1.0

    @property
    def start(self) -> int:
        """The start cell: the middle one, as far from either wall (goal)."""
        return (self.length - 1) // 2

    @property
    def goals(self) -> np.ndarray:
        """Goal cell per scene [num_scenes]: the left wall for even scenes, the right for odd."""
        return np.where(np.arange(self.num_scenes) % 2 == 0, 0, self.length - 1)

    @property
    def payoffs(self) -> np.ndarray:
        """Reward per step on the goal, per scene [num_scenes]: reward_scale / (1 + m // 2)."""
        return self.reward_scale / (1 + np.arange(self.num_scenes) // 2)

    @property
    def moves(self) -> np.ndarray:
        return np.asarray(MOVES[self.num_actions], dtype=np.int64)

    @property
    def obs_dim(self) -> int:
        return self.length + self.horizon + 1 + self.num_scenes

    def observe(self, t: np.ndarray | int, cell: np.ndarray | int, scene: np.ndarray | int):
        """Observations for arrays (broadcast together) of time steps, cells and scenes.

        Returns float32 [..., obs_dim]. The one function that both the env and
        the history tree use, so the two cannot disagree.
        """
        t, cell, scene = np.broadcast_arrays(np.asarray(t), np.asarray(cell), np.asarray(scene))
        obs = np.zeros((*t.shape, self.obs_dim), dtype=np.float32)
        np.put_along_axis(obs, cell[..., None], 1.0, axis=-1)
        np.put_along_axis(obs, self.length + t[..., None], 1.0, axis=-1)
        cue = np.zeros((*t.shape, self.num_scenes), dtype=np.float32)
        np.put_along_axis(cue, scene[..., None], 1.0, axis=-1)
        obs[..., self.length + self.horizon + 1 :] = cue * (t < self.cue_steps)[..., None]
        return obs

    def step_cells(self, cell: np.ndarray | int, action: np.ndarray | int) -> np.ndarray:
        """Next cells, bounded by the walls."""
        return np.clip(np.asarray(cell) + self.moves[np.asarray(action)], 0, self.length - 1)

    def rewards(self, next_cell: np.ndarray, scene: np.ndarray | int) -> np.ndarray:
        """Reward of arriving at ``next_cell`` in ``scene``: its payoff on its goal, else 0."""
        scene = np.asarray(scene)
        return np.where(np.asarray(next_cell) == self.goals[scene], self.payoffs[scene], 0.0)


def resolve_testbed_config(config: Mapping[str, Any] | None) -> TestbedSpec:
    """The defaults merged with ``config``.

    Raises ValueError naming the first bad key and its allowed values.
    """
    cfg = resolve_options(
        config,
        DEFAULT_TESTBED_CONFIG,
        message=lambda unknown: (
            f"unknown testbed config key {unknown[0]!r}; "
            f"allowed keys: {list(DEFAULT_TESTBED_CONFIG)}"
        ),
    )

    def check(key: str, ok: Callable[[int], bool], allowed: str) -> None:
        if not (is_int(cfg[key]) and ok(cfg[key])):
            raise ValueError(f"testbed config {key!r} = {cfg[key]!r}; allowed: {allowed}")

    check("length", lambda n: n >= 3 and n % 2 == 1, "odd integers >= 3 (the start is the middle)")
    check(
        "num_scenes",
        lambda n: 2 <= n <= MAX_SCENES,
        f"integers in [2, {MAX_SCENES}] (exact values enumerate every scene's histories)",
    )
    check(
        "horizon",
        lambda n: 1 <= n <= MAX_HORIZON,
        f"integers in [1, {MAX_HORIZON}] (exact values enumerate num_actions ** horizon histories)",
    )
    check(
        "num_actions",
        lambda n: n in MOVES,
        f"{sorted(MOVES)} ((left, right) or (left, stay, right))",
    )
    check(
        "cue_steps",
        lambda n: 1 <= n <= cfg["horizon"],
        f"integers in [1, horizon = {cfg['horizon']}]",
    )
    scale = cfg["reward_scale"]
    if not (is_number(scale) and math.isfinite(scale) and scale > 0):
        raise ValueError(f"testbed config 'reward_scale' = {scale!r}; allowed: finite numbers > 0")
    sizes = {key: int(value) for key, value in cfg.items() if key != "reward_scale"}
    return TestbedSpec(**sizes, reward_scale=float(scale))


class MultiSceneTestbed(gym.Env):
    """The testbed as a gymnasium env (see the module docstring for the design).

    Config keys (all optional; defaults in ``DEFAULT_TESTBED_CONFIG``):
    ``num_scenes`` (4), ``length`` (5), ``horizon`` (8), ``num_actions`` (3),
    ``cue_steps`` (1). ``reset(options={"scene": m})`` plays scene m instead
    of a uniformly drawn one (for analyses that compare scenes step by step).
    """

    metadata = {"render_modes": []}

    def __init__(self, config: Mapping[str, Any] | None = None):
        self.testbed = resolve_testbed_config(config)
        self.observation_space = gym.spaces.Box(0.0, 1.0, (self.testbed.obs_dim,), np.float32)
        self.action_space = gym.spaces.Discrete(self.testbed.num_actions)
        self._scene = 0
        self._t = 0
        self._cell = self.testbed.start
        self._done = True

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        scene = (options or {}).get("scene")
        if scene is None:
            scene = int(self.np_random.integers(self.testbed.num_scenes))
        elif not (is_int(scene) and 0 <= scene < self.testbed.num_scenes):
            raise ValueError(
                f"reset option 'scene' = {scene!r}; allowed: integers in "
                f"[0, {self.testbed.num_scenes - 1}]"
            )
        self._scene, self._t, self._cell, self._done = int(scene), 0, self.testbed.start, False
        return self._observation(), {"level_seed": self._scene}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._done:
            raise RuntimeError("step() after the episode ended; call reset() first")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        self._cell = int(self.testbed.step_cells(self._cell, int(action)))
        reward = float(self.testbed.rewards(self._cell, self._scene))
        self._t += 1
        self._done = self._t >= self.testbed.horizon
        return self._observation(), reward, self._done, False, {"level_seed": self._scene}

    def _observation(self) -> np.ndarray:
        return self.testbed.observe(self._t, self._cell, self._scene)


@dataclass(frozen=True)
class ExactValues:
    """Exact values and on-policy probabilities of every decision node of the history tree.

    Lists are indexed by the depth t = 0 .. horizon - 1 (the nodes where an
    action is chosen). At depth t the nodes of scene m are the num_actions ** t
    action prefixes (a_0 .. a_{t-1}), numbered in base num_actions with a_0 the
    most significant digit, so node i's child by action a is node
    ``i * num_actions + a`` at depth t + 1. Arrays per depth:

    - ``histories[t]``: [S, A**t, t + 1, obs_dim], observations o_0 .. o_t;
    - ``cells[t]``: [S, A**t], the current cell;
    - ``policy[t]``: [S, A**t, A], pi(a | h);
    - ``rewards[t]``: [S, A**t, A], r_M(h, a);
    - ``values[t]``: [S, A**t], the true V(h, M);
    - ``reach[t]``: [S, A**t], P(M) P(h | M, pi), the probability that an
      on-policy episode is in scene M and passes h (sums to 1 over each depth).
    """

    spec: TestbedSpec
    gamma: float
    histories: list[np.ndarray]
    cells: list[np.ndarray]
    policy: list[np.ndarray]
    rewards: list[np.ndarray]
    values: list[np.ndarray]
    reach: list[np.ndarray]

    @property
    def visitation(self) -> list[np.ndarray]:
        """On-policy distribution of (h, M) over all decision steps: reach / horizon (sums to 1).

        An episode passes exactly one node per depth, so this is the
        distribution of the (history, scene) pair at a uniformly chosen step of
        an on-policy episode: the expectation E_{s, M} of Theorem 1.
        """
        return [reach / self.spec.horizon for reach in self.reach]

    def expected_return(self) -> float:
        """J = E_M[V(h_0, M)], the policy's expected discounted return."""
        return float((self.reach[0] * self.values[0]).sum())

    def sample_episodes(self, num_episodes: int, rng: np.random.Generator) -> EpisodeSample:
        """On-policy episodes drawn from the tree (scene uniform, actions from ``policy``).

        The same distribution as rollouts of the env under the policy (the
        tree holds the env's exact dynamics), without stepping it.
        """
        spec = self.spec
        scenes = rng.integers(spec.num_scenes, size=num_episodes)
        nodes = np.zeros((num_episodes, spec.horizon), dtype=np.int64)
        actions = np.zeros_like(nodes)
        rewards = np.zeros((num_episodes, spec.horizon))
        node = np.zeros(num_episodes, dtype=np.int64)
        for t in range(spec.horizon):
            cdf = self.policy[t][scenes, node].cumsum(-1)
            # Inverse-CDF sampling; the clip guards a last cdf entry rounded below 1.
            action = np.minimum((cdf < rng.random((num_episodes, 1))).sum(-1), spec.num_actions - 1)
            nodes[:, t], actions[:, t] = node, action
            rewards[:, t] = self.rewards[t][scenes, node, action]
            node = node * spec.num_actions + action
        observations = self.histories[-1][scenes, nodes[:, -1]]
        return EpisodeSample(scenes, nodes, actions, rewards, observations)


@dataclass(frozen=True)
class EpisodeSample:
    """Episodes as tree paths: ``nodes[k, t]`` is episode k's node at depth t (see ExactValues).

    ``scenes`` [n]; ``nodes``, ``actions``, ``rewards`` [n, horizon];
    ``observations`` [n, horizon, obs_dim] (o_0 .. o_{horizon-1}, the
    observations the actions were chosen on).
    """

    scenes: np.ndarray
    nodes: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    observations: np.ndarray

    def returns(self, gamma: float) -> np.ndarray:
        """Discounted returns-to-go G_t = sum_{k >= t} gamma^(k - t) r_k, [n, horizon]."""
        returns = np.zeros_like(self.rewards)
        future = np.zeros(len(self.rewards))
        for t in reversed(range(self.rewards.shape[1])):
            future = self.rewards[:, t] + gamma * future
            returns[:, t] = future
        return returns

    def node_values(self, per_node: list[np.ndarray]) -> np.ndarray:
        """Per-node quantities (lists per depth, [S, A**t]) along the episodes: [n, horizon]."""
        return np.stack(
            [per_node[t][self.scenes, self.nodes[:, t]] for t in range(len(per_node))], 1
        )


def history_tree(spec: TestbedSpec) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Histories, cells and rewards of every decision node, per depth (see :class:`ExactValues`)."""
    scenes = np.arange(spec.num_scenes)[:, None]
    cells = [np.full((spec.num_scenes, 1), spec.start, dtype=np.int64)]
    histories = [spec.observe(0, cells[0], scenes)[:, :, None, :]]
    rewards = []
    for t in range(spec.horizon):
        next_cells = spec.step_cells(cells[t][..., None], np.arange(spec.num_actions))
        rewards.append(spec.rewards(next_cells, scenes[..., None]))
        if t + 1 < spec.horizon:
            next_cells = next_cells.reshape(spec.num_scenes, -1)
            parents = np.repeat(histories[t], spec.num_actions, axis=1)
            new_obs = spec.observe(t + 1, next_cells, scenes)[:, :, None, :]
            cells.append(next_cells)
            histories.append(np.concatenate([parents, new_obs], axis=2))
    return histories, cells, rewards


def exact_values(
    env_config: Mapping[str, Any] | None, policy_fn: PolicyFn, gamma: float
) -> ExactValues:
    """True V(h, M) and on-policy probabilities for a history-dependent policy.

    Args:
        env_config: the testbed config.
        policy_fn: histories [B, t + 1, obs_dim] (float32, o_0 .. o_t) ->
            probabilities of the action at step t [B, num_actions]. It is
            called once per depth with every node of that depth (all scenes)
            in one batch.
        gamma: the discount factor.
    """
    spec = resolve_testbed_config(env_config)
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma = {gamma!r}; allowed: [0, 1]")
    histories, cells, rewards = history_tree(spec)
    policy = []
    for t, hist in enumerate(histories):
        probs = np.asarray(policy_fn(hist.reshape(-1, t + 1, spec.obs_dim)), dtype=np.float64)
        expected = (hist.shape[0] * hist.shape[1], spec.num_actions)
        if probs.shape != expected:
            raise ValueError(
                f"policy_fn returned shape {probs.shape} at depth {t}; expected {expected}"
            )
        if (probs < 0).any() or not np.allclose(probs.sum(-1), 1.0, atol=1e-5):
            raise ValueError(
                f"policy_fn returned rows that are not probability vectors at depth {t}"
            )
        policy.append(probs.reshape(*hist.shape[:2], spec.num_actions))

    values: list[np.ndarray] = [np.empty(0)] * spec.horizon
    next_values = np.zeros((spec.num_scenes, spec.num_actions**spec.horizon))
    for t in reversed(range(spec.horizon)):
        q = rewards[t] + gamma * next_values.reshape(rewards[t].shape)
        values[t] = (policy[t] * q).sum(-1)
        next_values = values[t]

    reach = [np.full((spec.num_scenes, 1), 1.0 / spec.num_scenes)]
    for t in range(spec.horizon - 1):
        reach.append((reach[t][..., None] * policy[t]).reshape(spec.num_scenes, -1))
    return ExactValues(spec, float(gamma), histories, cells, policy, rewards, values, reach)


def optimal_return(env_config: Mapping[str, Any] | None, gamma: float) -> float:
    """The best expected return, E_M[max_pi V(h_0, M)], as a reference for trained agents.

    Computed per scene on the (time, cell) state space; a history policy
    attains it because the cue reveals the scene at t = 0.
    """
    spec = resolve_testbed_config(env_config)
    next_cells, rewards = _state_space_model(spec)
    values = np.zeros((spec.length, spec.num_scenes))
    for _ in range(spec.horizon):
        values = (rewards + gamma * values[next_cells]).max(axis=1)
    return float(values[spec.start].mean())


def markov_policy_fn(env_config: Mapping[str, Any] | None, table: np.ndarray) -> PolicyFn:
    """A ``policy_fn`` for a Markov policy table [horizon, length, num_actions]: pi(a | t, cell).

    Reads t and the cell from the last observation of each history (the
    policy ignores the cue, so it is the same in every scene).
    """
    spec = resolve_testbed_config(env_config)
    table = _check_table(spec, table)

    def policy_fn(histories: np.ndarray) -> np.ndarray:
        last = histories[:, -1, :]
        cell = last[:, : spec.length].argmax(-1)
        t = last[:, spec.length : spec.length + spec.horizon + 1].argmax(-1)
        return table[t, cell]

    return policy_fn


def markov_values(
    env_config: Mapping[str, Any] | None, table: np.ndarray, gamma: float
) -> np.ndarray:
    """V(t, cell, M) [horizon + 1, length, num_scenes] of a Markov policy table, on the state space.

    The recursion runs over (t, cell) instead of histories: V(horizon, .) = 0,
    V(t, x, M) = sum_a pi(a | t, x) [r_M(x, a) + gamma V(t + 1, x', M)].
    """
    spec = resolve_testbed_config(env_config)
    table = _check_table(spec, table)
    next_cells, rewards = _state_space_model(spec)
    values = np.zeros((spec.horizon + 1, spec.length, spec.num_scenes))
    for t in reversed(range(spec.horizon)):
        q = rewards + gamma * values[t + 1][next_cells]  # [L, A, S]
        values[t] = np.einsum("la,las->ls", table[t], q)
    return values


def _state_space_model(spec: TestbedSpec) -> tuple[np.ndarray, np.ndarray]:
    """Next cell [L, A] and reward [L, A, S] of every (cell, action) (scene S), for DP on states."""
    next_cells = spec.step_cells(np.arange(spec.length)[:, None], np.arange(spec.num_actions))
    return next_cells, spec.rewards(next_cells[..., None], np.arange(spec.num_scenes))


def _check_table(spec: TestbedSpec, table: np.ndarray) -> np.ndarray:
    table = np.asarray(table, dtype=np.float64)
    expected = (spec.horizon, spec.length, spec.num_actions)
    if table.shape != expected:
        raise ValueError(f"policy table has shape {table.shape}; expected {expected}")
    if (table < 0).any() or not np.allclose(table.sum(-1), 1.0):
        raise ValueError("policy table rows must be probability vectors")
    return table
