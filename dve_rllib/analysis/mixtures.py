"""Gaussian mixtures scored by AIC: how many value clusters the levels form.

scikit-learn's ``GaussianMixture`` for each number of components C, on
standardized samples, with degenerate fits (a component of fewer than
MIN_COMPONENT_SAMPLES samples) refused; used by ``rllib analyze clusters``
(1-D fits per state) and ``rllib analyze aic`` (one fit of the levels'
value vectors, the choice of N_b). numpy and scikit-learn only.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from dve_rllib.analysis.errors import AnalysisError
from dve_rllib.analysis.threads import single_threaded

#: GMM settings shared by the per-state fits and the AIC curve. reg_covar acts
#: on standardized samples, i.e. relative to each dimension's spread.
GMM_MAX_ITER = 500
GMM_REG_COVAR = 1e-6
#: A GMM fit with a component of fewer (effective) samples is degenerate.
MIN_COMPONENT_SAMPLES = 3
DEFAULT_N_INIT = 5
COVARIANCE_TYPES = ("diag", "spherical")


@dataclass
class MixtureFit:
    """One GMM fit, in the units of the samples (not the standardized ones)."""

    components: int
    weights: np.ndarray  # [C]
    means: np.ndarray  # [C, D]
    stds: np.ndarray  # [C, D]
    log_likelihood: float  # total over the samples
    num_parameters: int
    aic: float
    bic: float

    def density(self, x: np.ndarray) -> np.ndarray:
        """The mixture's density at the points ``x`` (1-D fits only)."""
        x = np.asarray(x, dtype=np.float64)[:, None]
        means, stds = self.means[:, 0], self.stds[:, 0]
        gauss = np.exp(-0.5 * ((x - means) / stds) ** 2) / (stds * math.sqrt(2 * math.pi))
        return gauss @ self.weights

    def to_json(self) -> dict[str, Any]:
        return {
            "components": self.components,
            "weights": self.weights.tolist(),
            "means": self.means.tolist(),
            "stds": self.stds.tolist(),
            "log_likelihood": self.log_likelihood,
            "num_parameters": self.num_parameters,
            "aic": self.aic,
            "bic": self.bic,
        }


@dataclass
class MixtureSelection:
    """GMMs with 1..max components fit to the same samples, and the AIC choice.

    ``fits[C - 1]`` is None where every initialization of the C-component GMM
    was degenerate (see :func:`fit_mixtures`); such a C has no AIC.
    """

    fits: list[MixtureFit | None]
    num_samples: int
    kept_dims: np.ndarray  # the non-constant sample dimensions that were fit

    @property
    def aic(self) -> list[float | None]:
        return [None if fit is None else fit.aic for fit in self.fits]

    @property
    def aic_per_sample(self) -> list[float | None]:
        """AIC / N, the paper's curve (N = number of samples, here levels)."""
        return [None if fit is None else fit.aic / self.num_samples for fit in self.fits]

    @property
    def degenerate(self) -> list[int]:
        """The component counts C without a non-degenerate fit."""
        return [c for c, fit in enumerate(self.fits, start=1) if fit is None]

    @property
    def best(self) -> MixtureFit:
        """The fit with the smallest AIC (ties: fewer components)."""
        return min((fit for fit in self.fits if fit is not None), key=lambda fit: fit.aic)


def fit_mixtures(
    samples: np.ndarray,
    max_components: int,
    *,
    covariance_type: str = "diag",
    n_init: int = DEFAULT_N_INIT,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
) -> MixtureSelection:
    """Fits GMMs with C = 1..max_components to ``samples`` ([N] or [N, D]) and scores them by AIC.

    Each dimension is standardized first (and a constant one dropped: its
    density is degenerate and it says nothing about clusters). A per-dimension
    affine map shifts the log-likelihood of every C by the same constant
    (-N * sum log scale), so the AIC choice is unchanged; it makes sklearn's
    reg_covar and initialization scale-free. The reported log-likelihood, AIC,
    BIC, means and stds are converted back to the samples' own units.

    Each C runs ``n_init`` EM initializations and keeps the most likely one
    that is not degenerate: a component explaining fewer than
    MIN_COMPONENT_SAMPLES samples collapses onto them and its likelihood grows
    without bound (up to reg_covar), which would let AIC pick ever more
    components (measured: a 1-sample component won AIC on 150 synthetic
    3-cluster samples). Where all initializations are degenerate, C has no
    fit (None; mclust's BIC is NA in that case). ``progress(C)`` is called
    after each C.
    """
    from sklearn.mixture import GaussianMixture

    x = np.asarray(samples, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise AnalysisError(f"GMM samples must be [N] or [N, D], got shape {x.shape}")
    if covariance_type not in COVARIANCE_TYPES:
        raise AnalysisError(
            f"covariance type {covariance_type!r}; allowed: {list(COVARIANCE_TYPES)}"
        )
    num_samples = x.shape[0]
    if num_samples < MIN_COMPONENT_SAMPLES:
        raise AnalysisError(
            f"a GMM needs at least {MIN_COMPONENT_SAMPLES} samples, got {num_samples}"
        )
    if not 1 <= max_components <= num_samples:
        raise AnalysisError(
            f"{max_components} mixture components need 1 <= components <= samples; "
            f"there are {num_samples} samples"
        )
    kept = np.flatnonzero(np.ptp(x, axis=0) > 0)
    if kept.size == 0:
        raise AnalysisError(
            f"all {num_samples} samples are identical ({x[0].tolist()}): no mixture to fit"
        )
    x = x[:, kept]
    center, scale = x.mean(axis=0), x.std(axis=0)
    standardized = (x - center) / scale
    log_jacobian = num_samples * float(np.log(scale).sum())
    fits: list[MixtureFit | None] = []
    with single_threaded():
        for components in range(1, max_components + 1):
            random_state = np.random.RandomState(seed)
            best = None
            for _ in range(n_init):
                gmm = GaussianMixture(
                    n_components=components,
                    covariance_type=covariance_type,
                    max_iter=GMM_MAX_ITER,
                    reg_covar=GMM_REG_COVAR,
                    random_state=random_state,
                ).fit(standardized)
                if (gmm.weights_ * num_samples).min() < MIN_COMPONENT_SAMPLES:
                    continue
                log_likelihood = float(gmm.score(standardized)) * num_samples
                if best is None or log_likelihood > best[0]:
                    best = (log_likelihood, gmm)
            if best is None:
                fits.append(None)
            else:
                fits.append(
                    _mixture_fit(best[1], best[0] - log_jacobian, center, scale, num_samples)
                )
            if progress is not None:
                progress(components)
    return MixtureSelection(fits=fits, num_samples=num_samples, kept_dims=kept)


def _mixture_fit(
    gmm: Any, log_likelihood: float, center: np.ndarray, scale: np.ndarray, num_samples: int
) -> MixtureFit:
    """A fitted sklearn GaussianMixture on standardized samples, back in the samples' units."""
    components, dims = gmm.means_.shape
    diagonal = gmm.covariance_type == "diag"
    num_parameters = (
        components * dims + (components * dims if diagonal else components) + components - 1
    )
    variances = gmm.covariances_ if diagonal else gmm.covariances_[:, None]
    return MixtureFit(
        components=components,
        weights=gmm.weights_.copy(),
        means=gmm.means_ * scale + center,
        stds=np.sqrt(np.broadcast_to(variances, gmm.means_.shape)) * scale,
        log_likelihood=log_likelihood,
        num_parameters=num_parameters,
        aic=2 * num_parameters - 2 * log_likelihood,
        bic=num_parameters * math.log(num_samples) - 2 * log_likelihood,
    )


def choose_num_heads(
    true_values: np.ndarray, max_components: int, **fit_options: Any
) -> MixtureSelection:
    """The AIC over C for a [levels x states] matrix; N_b = ``.best.components``.

    The rows (levels) are the samples, each a J-dimensional vector of values
    (see docs/analyses.md for why); ``fit_options`` go to :func:`fit_mixtures`.
    """
    return fit_mixtures(true_values, max_components, **fit_options)
