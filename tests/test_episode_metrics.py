"""The paper's episode metrics (dve_rllib.episode_metrics) on recorded episodes."""

import math

import pytest

from dve_rllib.episode_metrics import Episode, navigation_efficiency, summarize, summarize_per_level

# Three CoinRun-like episodes on two levels: solved (10) in 100 and 50 steps, failed in 250.
RECORDED = [Episode(7, 10.0, 100), Episode(7, 10.0, 50), Episode(9, 0.0, 250)]


def test_summary_is_ratio_of_means_and_scaled_like_table_1():
    stats = summarize(RECORDED)
    assert stats["episodes"] == 3
    assert stats["mean_total_reward"] == pytest.approx(20 / 3)
    assert stats["mean_episode_length"] == pytest.approx(400 / 3)
    # (20/3) / (400/3) = 0.05, shown x 1e-2 as 5.0 (not the mean of per-episode ratios, 0.0833).
    assert stats["navigation_efficiency"] == pytest.approx(0.05)
    assert stats["navigation_efficiency_x1e-2"] == pytest.approx(5.0)


def test_per_level_summary():
    per_level = summarize_per_level(RECORDED)
    assert list(per_level) == [7, 9]
    assert per_level[7]["mean_total_reward"] == 10.0
    assert per_level[7]["mean_episode_length"] == 75.0
    assert per_level[7]["navigation_efficiency_x1e-2"] == pytest.approx(100 * 10 / 75)
    assert per_level[9]["navigation_efficiency"] == 0.0


def test_edge_cases():
    assert math.isnan(navigation_efficiency(1.0, 0.0))
    with pytest.raises(ValueError, match="no episodes"):
        summarize([])
    with pytest.raises(ValueError, match="length"):
        Episode(1, 1.0, 0)
