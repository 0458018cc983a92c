"""NavigationEfficiencyMetrics: Table 1's navigation efficiency of each result, under ``dve/``.

An RLlib callback, installed by the DVE configs in front of the user's
callbacks (``episode_metrics.py`` defines the metric).
"""

from __future__ import annotations

from ray.rllib.callbacks.callbacks import RLlibCallback
from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    EPISODE_LEN_MEAN,
    EPISODE_RETURN_MEAN,
    EVALUATION_RESULTS,
)

from dve_rllib.algorithms.dve_algorithm import RESULTS_KEY
from dve_rllib.episode_metrics import NAV_EFFICIENCY_DISPLAY_SCALE, navigation_efficiency


class NavigationEfficiencyMetrics(RLlibCallback):
    """Adds ``dve/{train,evaluation}_navigation_efficiency_x1e-2`` to each training result."""

    def on_train_result(self, *, algorithm, result: dict, **kwargs) -> None:
        super().on_train_result(algorithm=algorithm, result=result, **kwargs)
        result.setdefault(RESULTS_KEY, {}).update(navigation_efficiencies(result))


def navigation_efficiencies(result: dict) -> dict[str, float]:
    """Table 1's navigation efficiency (x 1e-2) of the training and the evaluation episodes."""
    out = {}
    groups = {
        "train": result.get(ENV_RUNNER_RESULTS, {}),
        "evaluation": result.get(EVALUATION_RESULTS, {}).get(ENV_RUNNER_RESULTS, {}),
    }
    for name, metrics in groups.items():
        if EPISODE_RETURN_MEAN in metrics and EPISODE_LEN_MEAN in metrics:
            efficiency = navigation_efficiency(
                metrics[EPISODE_RETURN_MEAN], metrics[EPISODE_LEN_MEAN]
            )
            out[f"{name}_navigation_efficiency_x1e-2"] = efficiency * NAV_EFFICIENCY_DISPLAY_SCALE
    return out
