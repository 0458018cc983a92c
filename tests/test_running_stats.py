"""Running mean/variance: baselines' prior, chunked updates and merges equal one pass."""

import numpy as np
import pytest

from dve_rllib.running_stats import INITIAL_COUNT, RunningMeanStd


def test_from_empty_it_is_numpys_mean_and_population_variance():
    x = np.random.default_rng(0).normal(3.0, 2.0, size=1000)
    stats = RunningMeanStd.empty()
    for chunk in np.array_split(x, 7):
        stats.update(chunk)
    assert stats.count == 1000
    assert stats.mean == pytest.approx(x.mean(), rel=1e-12)
    assert stats.var == pytest.approx(x.var(), rel=1e-12)


def test_baselines_prior_mean_zero_variance_one_with_weight_1e_4():
    stats = RunningMeanStd()
    stats.update(np.array([2.0, 4.0]))
    # Pooled with a pseudo-sample set (count 1e-4, mean 0, var 1):
    n, c = 2.0, INITIAL_COUNT
    mean = (n * 3.0) / (n + c)
    m2 = c * 1.0 + n * 1.0 + 3.0**2 * c * n / (n + c)
    assert stats.mean == pytest.approx(mean)
    assert stats.var == pytest.approx(m2 / (n + c))
    assert stats.count == pytest.approx(n + c)


def test_merging_deltas_equals_one_update_with_all_samples():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=50), rng.normal(5.0, 3.0, size=80)
    whole = RunningMeanStd()
    whole.update(np.concatenate([a, b]))
    merged = RunningMeanStd()
    for part in (a, b):
        delta = RunningMeanStd.empty()
        delta.update(part)
        merged.combine(delta)
    assert merged.to_state() == pytest.approx(whole.to_state())


def test_state_round_trip_and_empty_updates():
    stats = RunningMeanStd()
    stats.update(np.array([]))
    assert stats.to_state() == {"mean": 0.0, "var": 1.0, "count": INITIAL_COUNT}
    stats.update(np.array([[1.0, 2.0], [3.0, 4.0]]))
    assert RunningMeanStd.from_state(stats.to_state()) == stats
