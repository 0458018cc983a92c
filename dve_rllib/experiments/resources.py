"""Whether one trial of each experiment fits a cluster's resources, checked before a run starts."""

from __future__ import annotations

from collections.abc import Sequence

from dve_rllib.experiments.build import PreparedExperiment


def resource_problem(
    prepared: Sequence[PreparedExperiment],
    total: dict[str, float],
    has: str,
    only_named: bool = False,
) -> str | None:
    """Why a trial could never be placed on a cluster of `total` resources, or None.

    `has` words the cluster in the message ("the Ray cluster has"). With
    `only_named`, resources missing from `total` are not known, not absent.
    """
    for item in prepared:
        short = {
            k: v
            for k, v in item.resources.items()
            if (k in total or not only_named) and v > total.get(k, 0.0)
        }
        if short:
            have = {k: total.get(k, 0.0) for k in short}
            return (
                f"{item.spec.where}: one trial needs {_format_resources(item.resources)} "
                f"but {has} {_format_resources(have)}; lower num_env_runners, "
                "num_learners or their num_cpus_*/num_gpus_* settings (or raise --ray-num-cpus)"
            )
    return None


def _format_resources(resources: dict[str, float]) -> str:
    return ", ".join(f"{v:g} {k}" for k, v in sorted(resources.items()))
