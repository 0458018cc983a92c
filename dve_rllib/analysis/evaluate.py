"""The paper's metrics for a trained agent, or RLlib's own evaluation for other algorithms.

:func:`evaluate` (``rllib evaluate``) takes a checkpoint, or a trial
directory (its latest checkpoint). A DVEPPO checkpoint plays episodes on
the training levels or on unseen test levels (the level split of
``dve_rllib.procgen``) and reports mean total reward, mean episode length and
navigation efficiency (mean reward / mean length; Table 1 shows it x 1e-2),
optionally per level, and can write episodes as a GIF with the attention
weights alpha drawn beside the frames. A checkpoint of another RLlib
algorithm is restored with RLlib's ``Algorithm.from_checkpoint`` and
evaluated with ``Algorithm.evaluate`` on its own env and evaluation config
(:func:`evaluate_with_rllib`). A checkpoint trained on the navigation env
(SAVN's task, env name "navigation") is evaluated on a split, val or test,
by ``dve_rllib.navigation.evaluate.evaluate_navigation``.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from dve_rllib.analysis.errors import AnalysisError, require_positive
from dve_rllib.analysis.outputs import check_out_file, json_bytes, write_file
from dve_rllib.checkpoint.loading import CheckpointInfo, read_checkpoint, resolve_checkpoint
from dve_rllib.episode_metrics import Episode, summarize, summarize_per_level
from dve_rllib.procgen.evaluate import level_env_config

DEFAULT_LEVELS = "test"
DEFAULT_NUM_ENVS = 8
DEFAULT_EPISODES = 100  # ProcGen and RLlib's evaluation; navigation: 250 per room type


def evaluate(
    checkpoint: str | os.PathLike,
    *,
    episodes: int | None = None,
    levels: str | None = None,
    split: str | None = None,
    per_level: bool = False,
    explore: bool = True,
    num_envs: int | None = None,
    seed: int = 0,
    out: str | os.PathLike | None = None,
    gif: str | os.PathLike | None = None,
    gif_episodes: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[dict[str, Any], list[Path]]:
    """Evaluates a checkpoint (or a trial directory's latest) over ``episodes`` episodes.

    ``episodes`` defaults to 100 (navigation: 250 per room type, SAVN's).
    A navigation checkpoint: ``split`` "val" (default) or "test", played by
    ``navigation_eval.evaluate_navigation`` with ``explore``, ``num_envs``
    (default 4), ``seed`` and ``progress``; ``levels``, ``per_level`` and
    ``gif`` are ProcGen's and refused. ``split`` is refused for any other
    checkpoint.
    DVEPPO: ``levels`` "train" or "test" (default), ``num_envs`` games in
    parallel (default 8), actions sampled if ``explore`` else the most
    likely one, ``seed`` for the level sequence and the actions; the report
    holds the metrics of ``dve_rllib.episode_metrics.summarize``, per level too if
    ``per_level``; ``gif`` gets the first ``gif_episodes`` episodes.
    ``progress(done, total)`` is called after each episode. Another
    algorithm: :func:`evaluate_with_rllib`, which takes ``episodes``,
    ``explore`` and ``seed`` only (the others are DVEPPO's and refused).

    The report also goes to ``out`` as JSON. Returns it and the written
    paths. AnalysisError (naming the argument or path) for bad input, before
    anything is played.
    """
    require_positive(gif_episodes=gif_episodes)
    if episodes is not None:
        require_positive(episodes=episodes)
    if num_envs is not None:
        require_positive(num_envs=num_envs)
    for output in (out, gif):
        check_out_file(output)
    info = read_checkpoint(resolve_checkpoint(checkpoint))
    check_options(info, split=split, levels=levels, per_level=per_level, gif=gif is not None)
    if is_navigation_checkpoint(info):
        from dve_rllib.navigation.evaluate import DEFAULT_SPLIT, evaluate_navigation

        return evaluate_navigation(
            info,
            DEFAULT_SPLIT if split is None else split,
            episodes=episodes,
            explore=explore,
            num_envs=num_envs,
            seed=seed,
            out=out,
            progress=progress,
        )
    episodes = DEFAULT_EPISODES if episodes is None else episodes
    if info.is_dveppo:
        report, gif_bytes = _evaluate_dveppo(
            info,
            episodes=episodes,
            levels=DEFAULT_LEVELS if levels is None else levels,
            per_level=per_level,
            explore=explore,
            num_envs=DEFAULT_NUM_ENVS if num_envs is None else num_envs,
            seed=seed,
            gif_episodes=gif_episodes if gif is not None else 0,
            progress=progress,
        )
    else:
        dveppo_only = [
            name
            for name, given in (
                ("levels", levels is not None),
                ("per_level", per_level),
                ("num_envs", num_envs is not None),
                ("gif", gif is not None),
            )
            if given
        ]
        if dveppo_only:
            raise AnalysisError(
                f"{info.path}: a {info.algorithm} checkpoint is evaluated by RLlib's "
                f"Algorithm.evaluate on its own env and evaluation config; "
                f"{', '.join(dveppo_only)} only apply to DVEPPO checkpoints"
            )
        report = evaluate_with_rllib(info, episodes=episodes, explore=explore, seed=seed)
        gif_bytes = None
    written = []
    if out is not None:
        written.append(write_file(out, json_bytes(report)))
    if gif_bytes is not None:
        written.append(write_file(gif, gif_bytes))
    return report, written


def check_options(
    info: CheckpointInfo,
    *,
    split: str | None = None,
    levels: str | None = None,
    per_level: bool = False,
    gif: bool = False,
) -> None:
    """AnalysisError if an option does not apply to the checkpoint's env.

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
        from dve_rllib.navigation.evaluate import NAVIGATION_ENV

        levels_hint = (
            "; its level sets are chosen with levels (train or test)" if info.is_dveppo else ""
        )
        raise AnalysisError(
            f"{info.path}: split {split!r} only applies to checkpoints of the "
            f"{NAVIGATION_ENV!r} env; this {info.algorithm} checkpoint is of env "
            f"{info.config.get('env')!r}{levels_hint}"
        )


def is_navigation_checkpoint(info: CheckpointInfo) -> bool:
    """Whether a checkpoint trained on the navigation env (see ``navigation_eval``)."""
    from dve_rllib.navigation.evaluate import is_navigation_checkpoint as is_navigation

    return is_navigation(info)


def _evaluate_dveppo(
    info: CheckpointInfo,
    *,
    episodes: int,
    levels: str,
    per_level: bool,
    explore: bool,
    num_envs: int,
    seed: int,
    gif_episodes: int,
    progress: Callable[[int, int], None] | None,
) -> tuple[dict[str, Any], bytes | None]:
    from dve_rllib.procgen.evaluate import load_agent, play_episodes

    agent = load_agent(info.path)
    env_config = level_env_config(agent.env_config, levels)
    records = play_episodes(
        agent,
        env_config,
        episodes,
        explore=explore,
        record_frames=gif_episodes > 0,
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
    gif_bytes = None
    if gif_episodes > 0:
        from dve_rllib.analysis.figures import attention_gif

        gif_bytes = attention_gif(records[:gif_episodes])
    return report, gif_bytes


def evaluate_with_rllib(
    checkpoint: str | os.PathLike | CheckpointInfo,
    *,
    episodes: int = 100,
    explore: bool = True,
    seed: int = 0,
) -> dict[str, Any]:
    """RLlib's own evaluation of any algorithm checkpoint: ``Algorithm.evaluate``.

    The algorithm is restored with ``Algorithm.from_checkpoint`` from its
    checkpointed config, changed only so that it evaluates here: one
    evaluation of ``episodes`` episodes on the local evaluation env runner
    (``evaluation_num_env_runners=0``, no training env runners, a local
    learner on CPU), with the algorithm's own env and evaluation config,
    ``explore`` as the evaluation's exploration and ``seed`` as its seed.
    Uses the connected Ray cluster if ``ray.init`` was called, else a local
    Ray instance on 127.0.0.1 for the duration. The report holds RLlib's
    episode figures under RLlib's names.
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

    import dve_rllib

    require_positive(episodes=episodes)
    info = checkpoint if isinstance(checkpoint, CheckpointInfo) else read_checkpoint(checkpoint)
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
    return report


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
