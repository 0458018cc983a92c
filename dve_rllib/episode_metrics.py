"""The paper's episode metrics: total reward, episode length, navigation efficiency.

Navigation efficiency = mean episode reward / mean episode length (paper sec.
7, Table 1, shown there x 1e-2, i.e. multiplied by 100). Plain python/numpy:
used by ``rllib evaluate``, the results table and the tests.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

# Table 1 shows navigation efficiency "[x 1e-2]": the ratio times 100.
NAV_EFFICIENCY_DISPLAY_SCALE = 100.0


@dataclass(frozen=True)
class Episode:
    """One finished episode: its level (MDP id), total reward and length in steps."""

    level_seed: int
    total_reward: float
    length: int

    def __post_init__(self) -> None:
        if self.length < 1:
            raise ValueError(f"episode length must be >= 1, got {self.length}")


def navigation_efficiency(mean_reward: float, mean_length: float) -> float:
    """mean reward / mean episode length (the ratio of means, as in the paper); NaN if no length."""
    if not mean_length or math.isnan(mean_length):
        return math.nan
    return mean_reward / mean_length


def summarize(episodes: Iterable[Episode]) -> dict[str, float]:
    """Mean total reward, mean length, navigation efficiency (raw and x 1e-2) and count."""
    episodes = list(episodes)
    if not episodes:
        raise ValueError("no episodes to summarize")
    mean_reward = sum(e.total_reward for e in episodes) / len(episodes)
    mean_length = sum(e.length for e in episodes) / len(episodes)
    efficiency = navigation_efficiency(mean_reward, mean_length)
    return {
        "episodes": len(episodes),
        "mean_total_reward": mean_reward,
        "mean_episode_length": mean_length,
        "navigation_efficiency": efficiency,
        "navigation_efficiency_x1e-2": efficiency * NAV_EFFICIENCY_DISPLAY_SCALE,
    }


def summarize_per_level(episodes: Iterable[Episode]) -> dict[int, dict[str, float]]:
    """summarize() for each level seed, ordered by seed."""
    by_level: dict[int, list[Episode]] = {}
    for episode in episodes:
        by_level.setdefault(episode.level_seed, []).append(episode)
    return {seed: summarize(by_level[seed]) for seed in sorted(by_level)}
