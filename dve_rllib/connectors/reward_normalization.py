"""Reward normalisation as OpenAI baselines' ``VecNormalize(ob=False, ret=True)`` does it.

:class:`NormalizeRewards` (env runners) scales each reward by the running std of
the discounted returns and records it in the episode; :class:`UseNormalizedRewards`
(first learner piece) trains on the recorded rewards. Where they run, and how
several env runners merge their statistics: docs/ppo2.md.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.core import COMPONENT_ENV_TO_MODULE_CONNECTOR
from ray.rllib.utils.annotations import override

from dve_rllib.running_stats import RunningMeanStd

#: ``custom_data`` key of the per-episode record (``SingleAgentEpisode.cut`` copies it on).
RECORD_KEY = "dve_reward_normalization"
#: baselines' VecNormalize epsilon under the square root.
EPSILON = 1e-8


class NormalizeRewards(ConnectorV2):
    """Env-to-module piece: records VecNormalize-scaled rewards in each episode.

    It leaves the batch to the module unchanged. Per episode chunk it keeps
    ``custom_data[RECORD_KEY] = {"t_started", "return", "rewards"}``: the
    chunk's first env step, the running discounted return so far and the
    normalised reward of each step of the chunk.
    """

    def __init__(
        self,
        input_observation_space=None,
        input_action_space=None,
        *,
        gamma: float,
        clip: float = 10.0,
        **kwargs,
    ):
        super().__init__(input_observation_space, input_action_space, **kwargs)
        self.gamma = float(gamma)
        self.clip = float(clip)
        # The statistics as of the last sync plus this runner's own updates, and
        # those updates alone (what `merge_states` adds to the merged statistics).
        self._stats = RunningMeanStd()
        self._delta = RunningMeanStd.empty()

    @property
    def stats(self) -> RunningMeanStd:
        """The statistics this env runner scales with (a copy)."""
        return RunningMeanStd(**self._stats.to_state())

    @override(ConnectorV2)
    def __call__(self, *, rl_module, batch, episodes, **kwargs) -> Any:
        pending: list[tuple[dict, float, float]] = []  # (record, reward, running return)
        for episode in self.single_agent_episode_iterator(episodes, agents_that_stepped_only=False):
            record = episode.custom_data.get(RECORD_KEY)
            if record is None or record["t_started"] != episode.t_started:
                # A new episode, or the next chunk of an ongoing one (cut() copied
                # the record, whose running return carries over).
                ret = 0.0 if record is None else record["return"]
                record = {"t_started": episode.t_started, "return": ret, "rewards": []}
                episode.custom_data[RECORD_KEY] = record
            done = len(record["rewards"])  # steps of this chunk already scaled
            if len(episode) > done:
                rewards = episode.get_rewards(slice(done, len(episode)))
                ret = record["return"]
                for reward in np.atleast_1d(rewards):
                    ret = self.gamma * ret + float(reward)
                    pending.append((record, float(reward), ret))
                record["return"] = ret
        if pending:
            returns = np.array([ret for _, _, ret in pending])
            self._stats.update(returns)
            self._delta.update(returns)
            scale = 1.0 / reward_scale(self._stats.to_state())
            for record, reward, _ in pending:
                record["rewards"].append(float(np.clip(reward * scale, -self.clip, self.clip)))
        return batch

    @override(ConnectorV2)
    def get_state(self, components=None, *, not_components=None, **kwargs) -> dict:
        return {"stats": self._stats.to_state(), "delta": self._delta.to_state()}

    @override(ConnectorV2)
    def set_state(self, state: dict) -> None:
        self._stats = RunningMeanStd.from_state(state["stats"])
        self._delta = RunningMeanStd.empty()

    @override(ConnectorV2)
    def merge_states(self, states: list[dict]) -> dict:
        # Called on the local env runner with the remote env runners' states:
        # the merged statistics are this runner's plus every remote's updates.
        merged = RunningMeanStd.from_state(self._stats.to_state())
        for state in states:
            merged.combine(RunningMeanStd.from_state(state["delta"]))
        return {"stats": merged.to_state(), "delta": RunningMeanStd.empty().to_state()}

    @override(ConnectorV2)
    def reset_state(self) -> None:
        self._stats = RunningMeanStd()
        self._delta = RunningMeanStd.empty()

    @override(ConnectorV2)
    def get_ctor_args_and_kwargs(self):
        return (
            (self.input_observation_space, self.input_action_space),
            {"gamma": self.gamma, "clip": self.clip},
        )


class UseNormalizedRewards(ConnectorV2):
    """Learner piece (first in the pipeline): the episodes' rewards become the recorded ones.

    It rewrites the rewards of the learner's copy of each episode chunk, before
    the value targets are computed; the env runners' episodes, and so their
    metrics, keep the raw rewards.
    """

    @override(ConnectorV2)
    def __call__(self, *, rl_module, batch, episodes, **kwargs) -> Any:
        for episode in self.single_agent_episode_iterator(episodes, agents_that_stepped_only=False):
            record = episode.custom_data.get(RECORD_KEY)
            if (
                record is None
                or record["t_started"] != episode.t_started
                or len(record["rewards"]) != len(episode)
            ):
                raise RuntimeError(
                    f"episode {episode.id_} (steps {episode.t_started}..{episode.t}) has no "
                    "normalised rewards recorded by the env runner's NormalizeRewards piece; "
                    "reward_normalization must be on for the env runners that sampled it"
                )
            # The buffer holds the lookback steps first, then this chunk's. It is
            # replaced, not written into: episodes that came through Ray's object
            # store hold read-only arrays (and `set_rewards` would check every
            # value against the reward space, with a warning each).
            buffer = episode.rewards
            lookback = list(buffer.data[: buffer.lookback])
            if episode.is_numpy:
                buffer.data = np.asarray(lookback + record["rewards"], dtype=np.float32)
            else:
                buffer.data = lookback + list(record["rewards"])
        return batch


def reward_scale(stats: dict[str, float]) -> float:
    """sqrt(var + 1e-8): what rewards are divided by (and normalised values multiplied by)."""
    return math.sqrt(stats["var"] + EPSILON)


def env_runner_stats(env_runner: Any) -> dict[str, float]:
    """The statistics an env runner's NormalizeRewards piece scales with, from its state.

    The same state the algorithm checkpoints; a module-level function, so that
    ``EnvRunnerGroup.foreach_env_runner`` can send it to remote env runners.
    """
    state = env_runner.get_state(components=COMPONENT_ENV_TO_MODULE_CONNECTOR)
    return state[COMPONENT_ENV_TO_MODULE_CONNECTOR][NormalizeRewards.__name__]["stats"]
