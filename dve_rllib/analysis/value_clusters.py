"""The clustering hypothesis (paper sec. 3.2, Fig. 1) and the AIC choice of N_b, from true values.

Both read a true-values file (:mod:`dve_rllib.analysis.true_values`):

- :func:`value_clusters` (``rllib analyze clusters``, paper Fig. 1): per
  state, the histogram of V(s_j, M_i) over the levels with a GMM fit
  (components chosen by AIC), next to the histogram of the trained critic's
  V_hat over the states most similar to s_j in CNN feature space: the
  critic's own spread over "the same" state.
- :func:`aic_choice` (``rllib analyze aic``, supp. "Finding the optimal
  number of dynamic nodes"): GMMs with C = 1..max components fit to the K
  levels as K samples of a J-dimensional value vector; N_b = argmin_C AIC.

The exact readings (neighbours, what the AIC fits) are documented in
docs/analyses.md.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dve_rllib.analysis.errors import AnalysisError, require_positive
from dve_rllib.analysis.mixtures import (
    COVARIANCE_TYPES,
    DEFAULT_N_INIT,
    MixtureSelection,
    choose_num_heads,
    fit_mixtures,
)
from dve_rllib.analysis.outputs import check_out_dir, figure_png, json_bytes, write_files
from dve_rllib.analysis.true_values import TrueValues, load_true_values

#: The files each analysis writes into its output directory.
CLUSTERS_FILES = ("clusters.png", "clusters.json")
AIC_FILES = ("aic.png", "aic.json")


def similar_states(
    pool_features: np.ndarray,
    target: np.ndarray,
    *,
    count: int,
    exclude: np.ndarray,
    min_distance: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """The ``count`` pool steps nearest to ``target`` in feature space: (indices, distances).

    Candidates are the steps not masked by ``exclude`` (the target's own
    episode: its neighbouring frames are near-copies of it) and farther than
    ``min_distance`` from the target (the paper's duplicate filter; 0 drops
    exact copies of the target's features). Nearest first.
    """
    distances = np.linalg.norm(pool_features - target[None, :], axis=1)
    candidates = np.flatnonzero(~exclude & (distances > min_distance))
    if len(candidates) < count:
        raise AnalysisError(
            f"neighbours {count}: too few states: only {len(candidates)} pool steps qualify "
            f"(other episodes, feature distance > {min_distance:g}); lower neighbours or min_distance"
        )
    nearest = candidates[np.argsort(distances[candidates], kind="stable")[:count]]
    return nearest, distances[nearest]


def value_clusters(
    true_values_file: str | os.PathLike,
    out: str | os.PathLike,
    *,
    state: Sequence[int] | None = None,
    states: int = 4,
    neighbours: int = 200,
    min_distance: float = 0.0,
    max_components: int = 10,
    n_init: int = DEFAULT_N_INIT,
    seed: int = 0,
) -> tuple[dict[str, Any], list[Path]]:
    """Fig. 1 for the given ``state`` indices j, else for ``states`` states drawn at random.

    Per state: the true values V(s_j, M_i) over the levels with a GMM
    (components chosen by AIC over 1..``max_components``), and the trained
    critic's V_hat over the ``neighbours`` states nearest to s_j in CNN
    feature space (from other episodes, farther than ``min_distance``).
    ``seed`` seeds the state draw and the GMMs' ``n_init`` initializations.
    Writes :data:`CLUSTERS_FILES` into ``out``; returns the JSON report and
    the written paths.
    """
    from tqdm import tqdm

    from dve_rllib.analysis.figures import clusters_figure

    require_positive(neighbours=neighbours, max_components=max_components, n_init=n_init)
    if state is None:
        require_positive(states=states)
    check_out_dir(out)
    data = load_true_values(true_values_file)
    chosen = _chosen_states(data, state, states, seed)
    if max_components > data.num_levels:
        raise AnalysisError(
            f"max_components {max_components}: too few levels: {data.path} has "
            f"{data.num_levels} levels, one GMM sample each"
        )
    if neighbours < max_components:
        raise AnalysisError(
            f"neighbours {neighbours} must be >= max_components {max_components} "
            "(the critic's values on them are fit by the same GMMs)"
        )
    episodes = data["pool_episode_ids"]
    pool_ids = [int(data["state_ids"][j]) for j in chosen]
    similar = [
        similar_states(
            data["pool_features"],
            data["features"][j],
            count=neighbours,
            exclude=episodes == episodes[pool_id],
            min_distance=min_distance,
        )
        for j, pool_id in zip(chosen, pool_ids, strict=True)
    ]
    results, fits = [], []
    for j, pool_id, (nearest, distances) in zip(
        tqdm(chosen, desc="fitting GMMs", unit="state"), pool_ids, similar, strict=True
    ):
        true = data.true_values[:, j]
        critic = data["pool_critic_values"][nearest]
        fit_options = {"n_init": n_init, "seed": seed}
        true_fits = fit_mixtures(true, max_components, **fit_options)
        critic_fits = fit_mixtures(critic, max_components, **fit_options)
        fits.append(true_fits)
        results.append(
            {
                "state": j,
                "level_seed": int(data["pool_level_seeds"][pool_id]),
                "critic_value": float(data["critic_values"][j]),
                "true_values": {
                    "samples": true,
                    "mean": float(true.mean()),
                    "std": float(true.std()),
                    **_selection_json(true_fits),
                },
                "similar_states": {
                    "pool_ids": nearest,
                    "feature_distance_min": float(distances[0]),
                    "feature_distance_max": float(distances[-1]),
                    "critic_values": critic,
                    "mean": float(critic.mean()),
                    "std": float(critic.std()),
                    **_selection_json(critic_fits),
                },
            }
        )
    figure = clusters_figure(data, results, fits)
    report = {
        "true_values_file": str(data.path),
        "levels": data.num_levels,
        "neighbours": neighbours,
        "min_distance": min_distance,
        "max_components": max_components,
        "states": results,
    }
    png, summary = CLUSTERS_FILES
    written = write_files(out, {png: figure_png(figure), summary: json_bytes(report)})
    return report, written


def _chosen_states(
    data: TrueValues, state: Sequence[int] | None, states: int, seed: int
) -> list[int]:
    if state is not None:
        bad = [j for j in state if not 0 <= j < data.num_states]
        if bad:
            raise AnalysisError(
                f"state {bad[0]}: {data.path} has {data.num_states} states (0..{data.num_states - 1})"
            )
        return list(dict.fromkeys(state))
    if states > data.num_states:
        raise AnalysisError(f"states {states}: too few states: {data.path} has {data.num_states}")
    rng = np.random.default_rng(seed)
    return sorted(int(j) for j in rng.choice(data.num_states, size=states, replace=False))


def _selection_json(selection: MixtureSelection) -> dict[str, Any]:
    best = selection.best
    return {
        "aic_per_components": dict(
            zip(range(1, len(selection.fits) + 1), selection.aic, strict=True)
        ),
        "best_components": best.components,
        "gmm_weights": best.weights,
        "gmm_means": best.means[:, 0],
        "gmm_stds": best.stds[:, 0],
    }


def aic_choice(
    true_values_file: str | os.PathLike,
    out: str | os.PathLike,
    *,
    max_components: int = 10,
    covariance: str = "diag",
    n_init: int = DEFAULT_N_INIT,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
) -> tuple[dict[str, Any], list[Path]]:
    """N_b = argmin_C AIC of GMMs with C = 1..``max_components`` fit to the true values.

    Each level is one sample of its J-dimensional value vector, fit with
    ``covariance`` ("diag" or "spherical") covariance, ``n_init`` EM
    initializations per C seeded by ``seed``; ``progress(C)`` is called
    after each C. Writes :data:`AIC_FILES` into ``out``; returns the JSON
    report (``num_heads`` is the choice) and the written paths.
    """
    from dve_rllib.analysis.figures import aic_figure

    require_positive(max_components=max_components, n_init=n_init)
    if covariance not in COVARIANCE_TYPES:
        raise AnalysisError(f"covariance {covariance!r}; allowed: {list(COVARIANCE_TYPES)}")
    check_out_dir(out)
    data = load_true_values(true_values_file)
    if max_components > data.num_levels:
        raise AnalysisError(
            f"max_components {max_components}: too few levels: {data.path} has "
            f"{data.num_levels} levels (the GMM samples); a GMM cannot have more components than samples"
        )
    selection = choose_num_heads(
        data.true_values,
        max_components,
        covariance_type=covariance,
        n_init=n_init,
        seed=seed,
        progress=progress,
    )
    report = {
        "true_values_file": str(data.path),
        "levels": data.num_levels,
        "states": data.num_states,
        "states_fit": int(len(selection.kept_dims)),
        "constant_states_dropped": int(data.num_states - len(selection.kept_dims)),
        "covariance": covariance,
        "components": list(range(1, len(selection.fits) + 1)),
        "aic": selection.aic,
        "aic_per_level": selection.aic_per_sample,
        "degenerate_components": selection.degenerate,
        "bic": [None if fit is None else fit.bic for fit in selection.fits],
        "log_likelihood": [None if fit is None else fit.log_likelihood for fit in selection.fits],
        "num_parameters": [None if fit is None else fit.num_parameters for fit in selection.fits],
        "num_heads": selection.best.components,
        "best_weights": selection.best.weights,
    }
    png, summary = AIC_FILES
    written = write_files(
        out, {png: figure_png(aic_figure(selection)), summary: json_bytes(report)}
    )
    return report, written
