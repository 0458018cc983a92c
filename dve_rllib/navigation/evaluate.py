"""SAVN's evaluation of a navigation checkpoint on a split (``rllib evaluate --split``).

:func:`evaluate_navigation` plays the first N episodes of the split's fixed
evaluation sequence with the checkpoint's module in this process
(:func:`play_navigation_episodes`) and reports SAVN's metrics
(``dve_rllib.navigation.metrics.aggregate``). How the episodes are chosen
and seeded: docs/cli.md (navigation).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dve_rllib.analysis.errors import AnalysisError, require_positive
from dve_rllib.analysis.outputs import check_out_file, json_bytes, write_file
from dve_rllib.checkpoint.loading import CheckpointInfo, read_checkpoint, resolve_checkpoint
from dve_rllib.navigation import metrics
from dve_rllib.navigation.env import NavigationEnv
from dve_rllib.rollouts import EpisodeRecorder, Progress, load_agent, play_episodes
from dve_rllib.variants import variant_of

#: The env name NavigationEnv is registered under (``dve_rllib.register_envs``).
NAVIGATION_ENV = "navigation"
#: The evaluation splits (the train split draws random episodes, not a fixed sequence).
EVAL_SPLITS = ("val", "test")
DEFAULT_SPLIT = "val"  # SAVN's --test_or_val default: test is for the selected model
#: SAVN's main_eval: 250 episodes per room type.
DEFAULT_EPISODES_PER_ROOM_TYPE = 250
DEFAULT_NAVIGATION_NUM_ENVS = 4
#: The base algorithm's name in the table: DVEIMPALA is this project's A3C stand-in,
#: SAVN (``dve_rllib.navigation.savn.algorithm``) the self-adaptive agent on the same learner.
BASE_NAMES = {"DVEIMPALA": "A3C", "DVEPPO": "PPO", "SAVN": "SAVN"}
# Env keys that place an env among RLlib's runners; the player sets its own.
_RUNNER_KEYS = ("vector_index", "num_envs_per_env_runner")
# torch and RLlib are heavy: imported inside the functions that play.


# ---------------------------------------------------------------- checkpoints


def is_navigation_checkpoint(info: CheckpointInfo) -> bool:
    """Whether the checkpoint's algorithm trained on NavigationEnv (by name or by class)."""
    env = info.config.get("env")
    if isinstance(env, str):
        return env == NAVIGATION_ENV or env.rsplit(".", 1)[-1] == "NavigationEnv"
    return isinstance(env, type) and issubclass(env, NavigationEnv)


def agent_label(info: CheckpointInfo) -> str:
    """The table's row label: A3C (scalar critic), Dynamic A3C (DVE / Sparse DVE critic).

    The variant is read from the config (``variants.variant_of``); the base
    name from the algorithm (DVEIMPALA: A3C, DVEPPO: PPO).
    """
    base = BASE_NAMES.get(info.algorithm, info.algorithm)
    variant = variant_of(info.config)
    if variant == "ppo":
        return base
    if variant == "dve":
        return f"Dynamic {base} (DVE)"
    if variant == "sparse_dve":
        return f"Dynamic {base} (Sparse DVE)"
    return f"{base} ({info.config.get('dve_value_head')!s} critic)"


def navigation_checkpoint(checkpoint: str | os.PathLike | CheckpointInfo) -> CheckpointInfo:
    """The checkpoint (or a trial's latest), read; AnalysisError unless a navigation DVE one."""
    info = (
        checkpoint
        if isinstance(checkpoint, CheckpointInfo)
        else read_checkpoint(resolve_checkpoint(checkpoint))
    )
    if not is_navigation_checkpoint(info):
        raise AnalysisError(
            f"{info.path}: a checkpoint of env {info.config.get('env')!r}, not of "
            f"{NAVIGATION_ENV!r}: only navigation checkpoints are evaluated on a split"
        )
    if not info.is_dveppo:
        raise AnalysisError(
            f"{info.path}: a {info.algorithm} checkpoint; the navigation evaluation plays "
            "dve_rllib's ActorCriticRLModule (DVEPPO, DVEIMPALA or SAVN checkpoints)"
        )
    return info


def check_split(split: str) -> str:
    if split not in EVAL_SPLITS:
        raise AnalysisError(f"split {split!r}: allowed are {', '.join(EVAL_SPLITS)}")
    return split


# ---------------------------------------------------------------- env config


def navigation_env_config(
    config: Mapping[str, Any],
    split: str,
    *,
    seed: int = 0,
    overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The env_config that evaluates a checkpoint's agent on ``split``.

    The training env_config, then the checkpoint's ``evaluation_config``
    env_config if that is for the same split (so ``rllib evaluate --split
    val`` plays what the evaluation runners played during training), then
    ``overrides``; ``split`` and ``seed`` are set last. Explicit ``scenes``
    that are not of ``split`` are dropped later (:func:`_split_scenes`).
    """
    check_split(split)
    env_config = dict(config.get("env_config") or {})
    evaluation = dict((config.get("evaluation_config") or {}).get("env_config") or {})
    if evaluation.get("split") == split:
        env_config.update(evaluation)
    env_config.update(overrides or {})
    for key in _RUNNER_KEYS:
        env_config.pop(key, None)
    env_config["split"] = split
    env_config["seed"] = int(seed)
    return env_config


def _split_scenes(env_config: dict[str, Any]) -> dict[str, Any]:
    """Keeps the explicit scenes of the split; with none left, the split's own scenes.

    A training config's explicit ``scenes`` are training scenes: evaluating
    on them would not be an evaluation on val or test.
    """
    scenes = env_config.get("scenes")
    if scenes is None:
        return env_config
    if isinstance(scenes, str):
        scenes = [scenes]
    probe = NavigationEnv({**env_config, "scenes": None})  # builds no scene: names only
    of_split = {name for names in probe.scenes_by_room.values() for name in names}
    kept = [name for name in scenes if name in of_split]
    return {**env_config, "scenes": kept or None}


def _make_envs(env_config: dict[str, Any], num_envs: int):
    try:
        return [
            NavigationEnv({**env_config, "vector_index": v, "num_envs_per_env_runner": num_envs})
            for v in range(num_envs)
        ]
    except (ValueError, ImportError, RuntimeError) as err:
        raise AnalysisError(f"env_config {env_config}: {err}") from None


# ---------------------------------------------------------------- playing


class NavigationRecorder(EpisodeRecorder):
    """SAVN's per-episode record; actions from a generator per episode, seeded by (seed, index).

    Env v of V plays the sequence's episodes v, v + V, ...: the record's
    ``index``, and what seeds its actions, so that neither depends on V.
    """

    def __init__(self, num_envs: int, *, explore: bool, seed: int):
        self.num_envs = num_envs
        self.explore = explore
        self.seed = int(seed)
        self.index = [0] * num_envs
        self.generators: list[Any] = [None] * num_envs

    def begin(self, lane: int, episode: int) -> None:
        import torch

        self.index[lane] = lane + episode * self.num_envs
        sequence = np.random.SeedSequence([self.seed, self.index[lane]])
        self.generators[lane] = torch.Generator().manual_seed(int(sequence.generate_state(1)[0]))

    def actions(self, out: dict[str, Any], lanes: Sequence[int]) -> list[int]:
        import torch
        from ray.rllib.core.columns import Columns

        logits = out[Columns.ACTION_DIST_INPUTS][:, 0]
        if not self.explore:
            return [int(logits[row].argmax()) for row in range(len(lanes))]
        actions = []
        for row, v in enumerate(lanes):
            probs = torch.softmax(logits[row], -1)
            actions.append(int(torch.multinomial(probs, 1, generator=self.generators[v])[0]))
        return actions

    def end(self, lane: int, info: dict[str, Any]) -> dict[str, Any]:
        record = metrics.record_of_final_info(info)
        return {
            "index": self.index[lane],
            "scene": info["scene"],
            "target": info["target"],
            **record,
        }


def play_navigation_episodes(
    module: Any,
    envs: Sequence[Any],
    num_episodes: int,
    *,
    explore: bool = True,
    seed: int = 0,
    progress: Progress | None = None,
) -> list[dict[str, Any]]:
    """Plays the first ``num_episodes`` episodes of the envs' evaluation sequence.

    ``envs`` are V NavigationEnvs of one split with vector_index v and
    num_envs_per_env_runner V (env v plays episodes v, v + V, ...); env v
    plays its share of the first ``num_episodes``, the first reset seeded
    with ``seed``. The module (an ActorCriticRLModule) is put in eval mode
    (no dropout). Returns one record per episode (``metrics.episode_metrics``
    plus index, scene and target), in sequence order.
    """
    require_positive(num_episodes=num_episodes)
    module.eval()
    recorder = NavigationRecorder(len(envs), explore=explore, seed=seed)
    records = play_episodes(
        module, list(envs), num_episodes, recorder, seed=seed, progress=progress
    )
    return sorted(records, key=lambda r: r["index"])


# ---------------------------------------------------------------- evaluation


def evaluate_navigation(
    checkpoint: str | os.PathLike | CheckpointInfo,
    split: str = DEFAULT_SPLIT,
    *,
    episodes: int | None = None,
    explore: bool = True,
    num_envs: int | None = None,
    seed: int = 0,
    env_config: Mapping[str, Any] | None = None,
    out: str | os.PathLike | None = None,
    progress: Progress | None = None,
) -> tuple[dict[str, Any], list[Path]]:
    """SAVN's metrics of a navigation checkpoint (or a trial's latest) on ``split``.

    ``episodes``: the first N of the split's evaluation sequence (default
    250 per room type, SAVN's); ``num_envs`` envs played in one batch
    (default 4; the report does not depend on it); ``seed`` chooses the
    episodes (the same for every checkpoint) and the sampled actions;
    ``env_config`` overrides keys of the checkpoint's env_config (see
    :func:`navigation_env_config`). The report: the keys of
    ``metrics.aggregate`` (``success``, ``spl``, ``total_reward``,
    ``episode_length``, ``<room_type>/...``, ``GreaterThan/<i>/...``), with
    checkpoint, algorithm, variant, label, split, episodes, explore, seed,
    env_config and ``per_episode``; also written to ``out`` as JSON. Returns
    it and the written paths. AnalysisError (naming the path or argument)
    before anything is played.
    """
    check_split(split)
    if episodes is not None:
        require_positive(episodes=episodes)
    if num_envs is not None:
        require_positive(num_envs=num_envs)
    check_out_file(out)
    info = navigation_checkpoint(checkpoint)
    report = evaluate_on_split(
        info,
        split,
        episodes=episodes,
        explore=explore,
        num_envs=DEFAULT_NAVIGATION_NUM_ENVS if num_envs is None else num_envs,
        seed=seed,
        overrides=env_config,
        progress=progress,
    )
    written = [write_file(out, json_bytes(report))] if out is not None else []
    return report, written


def evaluate_on_split(
    info: CheckpointInfo,
    split: str,
    *,
    episodes: int | None,
    explore: bool,
    num_envs: int,
    seed: int,
    overrides: Mapping[str, Any] | None,
    progress: Progress | None,
    agent: Any = None,
) -> dict[str, Any]:
    """:func:`evaluate_navigation`'s report of a read checkpoint, written nowhere."""
    env_config = _split_scenes(
        navigation_env_config(info.config, split, seed=seed, overrides=overrides)
    )
    probe = _make_envs(env_config, 1)[0]
    room_types = list(probe.room_types)
    if episodes is None:
        episodes = DEFAULT_EPISODES_PER_ROOM_TYPE * len(room_types)
    num_envs = min(num_envs, episodes)
    envs = _make_envs(env_config, num_envs)
    agent = agent or load_agent(info.path)
    records = play_navigation_episodes(
        agent.module, envs, episodes, explore=explore, seed=seed, progress=progress
    )
    return navigation_report(
        records,
        checkpoint=info.path,
        algorithm=info.algorithm,
        variant=variant_of(info.config),
        label=agent_label(info),
        split=split,
        explore=explore,
        seed=seed,
        env_config=env_config,
        room_types=room_types,
    )


def navigation_report(records: Sequence[Mapping[str, Any]], **about: Any) -> dict[str, Any]:
    """The report of played episodes: ``about`` (checkpoint, split, ...), the aggregates, the episodes."""
    aggregated = metrics.aggregate(records)
    report: dict[str, Any] = {**about, **aggregated}
    report["episodes"] = len(records)
    if "checkpoint" in report:
        report["checkpoint"] = str(report["checkpoint"])
    report["per_episode"] = [dict(r) for r in records]
    return report
