"""NavigationMetrics: SAVN's success, SPL and total reward per episode in RLlib's results.

``config.callbacks(NavigationMetrics)`` (``callbacks:
dve_rllib.navigation.callbacks.NavigationMetrics`` in YAML) logs them under
``env_runners/navigation/``, overall, per room type and per SAVN bucket.
"""

from __future__ import annotations

from typing import Any

from ray.rllib.callbacks.callbacks import RLlibCallback

from dve_rllib.navigation import metrics

RESULTS_KEY = "navigation"


class NavigationMetrics(RLlibCallback):
    """Logs each finished navigation episode's success, SPL, reward and length."""

    def on_episode_end(self, *, episode, env_runner, metrics_logger, **kwargs: Any) -> None:
        info = episode.get_infos(-1)
        if not isinstance(info, dict) or "spl" not in info:
            return  # not a navigation episode, or cut by RLlib before it ended
        record = metrics.record_of_final_info(info)
        window = env_runner.config.metrics_num_episodes_for_smoothing
        groups = [""]
        if record["room_type"]:
            groups.append(f"{record['room_type']}/")
        for threshold in metrics.BUCKETS:
            if metrics.in_bucket(record["shortest_path_length"], threshold):
                groups.append(f"{metrics.bucket_name(threshold)}/")
        for group in groups:
            for name in ("success", "spl", "total_reward", "episode_length"):
                metrics_logger.log_value(
                    (RESULTS_KEY, f"{group}{name}"),
                    float(record[name]),
                    reduce="mean",
                    window=window,
                )
