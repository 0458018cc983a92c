"""GMMs scored by AIC (``dve_rllib.analysis.mixtures``) on synthetic samples with known clusters."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.mixture import GaussianMixture

from dve_rllib.analysis import AnalysisError
from dve_rllib.analysis.mixtures import MIN_COMPONENT_SAMPLES, choose_num_heads, fit_mixtures
from tests.analysis.synthetic import three_cluster_levels, three_mode_samples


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
