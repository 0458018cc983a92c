"""Evaluating a checkpoint (``rllib evaluate``), one function per kind of checkpoint.

:func:`evaluate_procgen` plays a DVEPPO checkpoint on its training or unseen
test levels and reports the paper's metrics; :func:`evaluate_with_rllib`
runs RLlib's ``Algorithm.evaluate`` for any other algorithm; a navigation
checkpoint is played on a split by
``dve_rllib.navigation.evaluate.evaluate_navigation``.
:func:`evaluation_kind` tells which one a checkpoint takes.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import dve_rllib
from dve_rllib.analysis.errors import AnalysisError, require_positive
from dve_rllib.analysis.figures import attention_gif
from dve_rllib.analysis.outputs import check_out_file, json_bytes, write_file
from dve_rllib.checkpoint.loading import CheckpointInfo, read_checkpoint, resolve_checkpoint
from dve_rllib.episode_metrics import Episode, summarize, summarize_per_level
from dve_rllib.navigation.evaluate import NAVIGATION_ENV, is_navigation_checkpoint
from dve_rllib.procgen.evaluate import level_env_config, play_procgen_episodes
from dve_rllib.rollouts import load_agent

# Ray is heavy: imported inside the functions that restore or connect to it.

DEFAULT_LEVELS = "test"
DEFAULT_PROCGEN_NUM_ENVS = 8
DEFAULT_EPISODES = 100  # ProcGen and RLlib's evaluation; navigation: 250 per room type


def evaluation_kind(info: CheckpointInfo) -> str:
    """ "navigation" (env "navigation"), "procgen" (another DVEPPO checkpoint) or "rllib"."""
    if is_navigation_checkpoint(info):
        return "navigation"
    return "procgen" if info.is_dveppo else "rllib"


def check_options(
    info: CheckpointInfo,
    *,
    split: str | None = None,
    levels: str | None = None,
    per_level: bool = False,
    gif: bool = False,
) -> None:
    """AnalysisError if a navigation or ProcGen option does not apply to the checkpoint's env.

    ``split`` (val/test) is the navigation env's; ``levels``, ``per_level``
    and ``gif`` are ProcGen's level sets, per-level table and attention GIF.
    """
    if is_navigation_checkpoint(info):
        procgen_only = [
            name
            for name, given in (
                ("levels", levels is not None),
                ("per_level", per_level),
                ("gif", gif),
            )
            if given
        ]
        if procgen_only:
            raise AnalysisError(
                f"{info.path}: a navigation checkpoint is evaluated on a split "
                f"(split val or test); {', '.join(procgen_only)} only apply to ProcGen "
                "(DVEPPO) checkpoints"
            )
        return
    if split is not None:
        levels_hint = (
            "; its level sets are chosen with levels (train or test)" if info.is_dveppo else ""
        )
        raise AnalysisError(
            f"{info.path}: split {split!r} only applies to checkpoints of the "
            f"{NAVIGATION_ENV!r} env; this {info.algorithm} checkpoint is of env "
            f"{info.config.get('env')!r}{levels_hint}"
        )


def check_rllib_options(
    info: CheckpointInfo,
    *,
    levels: str | None = None,
    per_level: bool = False,
    num_envs: int | None = None,
    gif: bool = False,
) -> None:
    """AnalysisError naming the DVEPPO options given for a checkpoint of another algorithm."""
    dveppo_only = [
        name
        for name, given in (
            ("levels", levels is not None),
            ("per_level", per_level),
            ("num_envs", num_envs is not None),
            ("gif", gif),
        )
        if given
    ]
    if dveppo_only:
        raise AnalysisError(
            f"{info.path}: a {info.algorithm} checkpoint is evaluated by RLlib's "
            f"Algorithm.evaluate on its own env and evaluation config; "
            f"{', '.join(dveppo_only)} only apply to DVEPPO checkpoints"
        )


def evaluate_procgen(
    checkpoint: str | os.PathLike | CheckpointInfo,
    *,
    episodes: int = DEFAULT_EPISODES,
    levels: str = DEFAULT_LEVELS,
    per_level: bool = False,
    explore: bool = True,
    num_envs: int = DEFAULT_PROCGEN_NUM_ENVS,
    seed: int = 0,
    out: str | os.PathLike | None = None,
    gif: str | os.PathLike | None = None,
    gif_episodes: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[dict[str, Any], list[Path]]:
    """The paper's metrics of a DVEPPO checkpoint (or a trial directory's latest).

    Plays ``episodes`` episodes on the agent's ``levels``, "train" or "test"
    (the unseen ones), in ``num_envs`` parallel games, with actions sampled
    if ``explore`` else the most likely one; ``seed`` seeds the level
    sequence and the actions. The report holds the metrics of
    ``dve_rllib.episode_metrics.summarize``, per level too if
    ``per_level``; it goes to ``out`` as JSON, and ``gif`` gets the first
    ``gif_episodes`` episodes with alpha beside the frames.
    ``progress(done, total)`` is called after each episode. Returns the
    report and the written paths; AnalysisError (naming the argument or
    path) for bad input, before anything is played.
    """
    require_positive(gif_episodes=gif_episodes, episodes=episodes, num_envs=num_envs)
    for output in (out, gif):
        check_out_file(output)
    info = _info(checkpoint)
    agent = load_agent(info.path)
    env_config = level_env_config(agent.env_config, levels)
    records = play_procgen_episodes(
        agent,
        env_config,
        episodes,
        explore=explore,
        record_frames=gif is not None,
        num_envs=num_envs,
        seed=seed,
        progress=progress,
    )
    played = [Episode(r.level_seed, r.total_reward, r.length) for r in records]
    report: dict[str, Any] = {
        "checkpoint": str(agent.checkpoint),
        "algorithm": info.algorithm,
        "levels": levels,
        "env_config": env_config,
        "explore": explore,
        **summarize(played),
    }
    if per_level:
        report["per_level"] = {
            str(seed): stats for seed, stats in summarize_per_level(played).items()
        }
    written = []
    if out is not None:
        written.append(write_file(out, json_bytes(report)))
    if gif is not None:
        written.append(write_file(gif, attention_gif(records[:gif_episodes])))
    return report, written


def _info(checkpoint: str | os.PathLike | CheckpointInfo) -> CheckpointInfo:
    if isinstance(checkpoint, CheckpointInfo):
        return checkpoint
    return read_checkpoint(resolve_checkpoint(checkpoint))


def evaluate_with_rllib(
    checkpoint: str | os.PathLike | CheckpointInfo,
    *,
    episodes: int = DEFAULT_EPISODES,
    explore: bool = True,
    seed: int = 0,
    out: str | os.PathLike | None = None,
) -> tuple[dict[str, Any], list[Path]]:
    """RLlib's own evaluation of any algorithm checkpoint: ``Algorithm.evaluate``.

    The algorithm is restored with ``Algorithm.from_checkpoint`` from its
    checkpointed config, changed only so that it evaluates here: one
    evaluation of ``episodes`` episodes on the local evaluation env runner
    (``evaluation_num_env_runners=0``, no training env runners, a local
    learner on CPU), with the algorithm's own env and evaluation config,
    ``explore`` as the evaluation's exploration and ``seed`` as its seed.
    Uses the connected Ray cluster if ``ray.init`` was called, else a local
    Ray instance on 127.0.0.1 for the duration. The report holds RLlib's
    episode figures under RLlib's names; it also goes to ``out`` as JSON.
    Returns the report and the written paths.
    """
    from ray.rllib.algorithms.algorithm import Algorithm
    from ray.rllib.utils.error import EnvError
    from ray.rllib.utils.metrics import (
        ENV_RUNNER_RESULTS,
        EPISODE_LEN_MAX,
        EPISODE_LEN_MEAN,
        EPISODE_LEN_MIN,
        EPISODE_RETURN_MAX,
        EPISODE_RETURN_MEAN,
        EPISODE_RETURN_MIN,
        NUM_ENV_STEPS_SAMPLED,
        NUM_EPISODES,
    )

    require_positive(episodes=episodes)
    check_out_file(out)
    info = _info(checkpoint)
    config = dict(info.config)
    config.update(
        num_env_runners=0,
        num_learners=0,
        num_gpus_per_learner=0,
        evaluation_interval=config.get("evaluation_interval") or 1,
        evaluation_num_env_runners=0,
        evaluation_duration=episodes,
        evaluation_duration_unit="episodes",
        evaluation_parallel_to_training=False,
        evaluation_config={**(config.get("evaluation_config") or {}), "explore": explore},
        seed=seed,
    )
    dve_rllib.register()  # the checkpoint's env may be one of ours ("procgen", ...)
    with _connected_ray():
        try:
            algo = Algorithm.from_checkpoint(str(info.path), config=config)
        except (ValueError, KeyError, EnvError) as err:
            raise AnalysisError(
                f"{info.path}: RLlib cannot restore this {info.algorithm} checkpoint: {err}"
            ) from err
        try:
            results = algo.evaluate()[ENV_RUNNER_RESULTS]
        finally:
            algo.stop()
    figures = (
        NUM_EPISODES,
        EPISODE_RETURN_MEAN,
        EPISODE_RETURN_MIN,
        EPISODE_RETURN_MAX,
        EPISODE_LEN_MEAN,
        EPISODE_LEN_MIN,
        EPISODE_LEN_MAX,
        NUM_ENV_STEPS_SAMPLED,
    )
    report = {
        "checkpoint": str(info.path),
        "algorithm": info.algorithm,
        "env": info.config.get("env"),
        "explore": explore,
        "evaluation": "Algorithm.evaluate",
        **{name: _plain(results.get(name)) for name in figures},
    }
    written = [write_file(out, json_bytes(report))] if out is not None else []
    return report, written


def _plain(value: Any) -> Any:
    """A metric as a plain int or float (RLlib's may be numpy scalars)."""
    return value.item() if hasattr(value, "item") else value


@contextlib.contextmanager
def _connected_ray() -> Iterator[None]:
    """The connected Ray cluster, else a local instance on 127.0.0.1 until the block ends."""
    import ray

    from dve_rllib.local_ray.head import LOOPBACK, loopback_environment

    if ray.is_initialized():
        yield
        return
    loopback_environment()
    ray.init(address="local", _node_ip_address=LOOPBACK, include_dashboard=False)
    try:
        yield
    finally:
        ray.shutdown()
