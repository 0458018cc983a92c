"""ProcGen episodes of a trained agent: its level sets and what is kept of each episode.

:func:`play_procgen_episodes` plays an agent (``dve_rllib.rollouts.Agent``) on
its training or unseen test levels (:func:`level_env_config`) and returns
per episode its level seed, rewards, attention alpha, hypotheses mu,
values, LSTM latents, CNN features and, if asked, frames (:class:`EpisodeRecord`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from dve_rllib.analysis.errors import AnalysisError, require_positive
from dve_rllib.procgen.env import ProcgenVectorEnv, evaluation_env_config
from dve_rllib.rollouts import Agent, EpisodeRecorder, play_episodes

# torch and RLlib are heavy: imported inside the methods that play.

#: The level sets of a DVEPPO agent: its training levels, or the disjoint unseen test levels.
LEVEL_SETS = ("train", "test")


def level_env_config(agent_env_config: dict[str, Any], levels: str) -> dict[str, Any]:
    """The agent's training env_config restricted to its ``levels``, "train" or "test"."""
    if levels not in LEVEL_SETS:
        raise AnalysisError(f"levels {levels!r}; allowed: {list(LEVEL_SETS)}")
    env_config = {k: v for k, v in agent_env_config.items() if k != "num_envs"}
    if not env_config.get("num_levels"):
        if levels == "test":
            raise AnalysisError(
                "levels 'test': the agent trained on all levels (num_levels = 0), so no level is unseen"
            )
        return env_config
    if levels == "test":
        return evaluation_env_config(env_config)
    return {**env_config, "level_split": "train"}


@dataclass
class EpisodeRecord:
    """One played episode, step-aligned arrays (T = episode length)."""

    level_seed: int
    rewards: np.ndarray  # [T]
    alpha: np.ndarray  # [T, N_b]
    mu: np.ndarray  # [T, N_b]
    values: np.ndarray  # [T]
    latents: np.ndarray  # [T, latent]
    features: np.ndarray  # [T, features]
    frames: np.ndarray | None = None  # [T, H, W, C] uint8 when recorded
    solved: bool | None = None

    @property
    def total_reward(self) -> float:
        return float(self.rewards.sum())

    @property
    def length(self) -> int:
        return int(self.rewards.shape[0])


class ProcgenRecorder(EpisodeRecorder):
    """Keeps every step's reward, alpha, mu, value, latent and features (and frame)."""

    def __init__(self, num_envs: int, *, explore: bool, record_frames: bool, seed: int | None):
        import torch

        self.explore = explore
        self.record_frames = record_frames
        self.generator = torch.Generator().manual_seed(0 if seed is None else seed)
        self.steps: list[dict[str, list]] = [{} for _ in range(num_envs)]

    def forward(self, module: Any, batch: dict[str, Any]) -> dict[str, Any]:
        from ray.rllib.core.columns import Columns

        out = module.forward_train(batch)
        values = module.compute_values(batch, embeddings=out[Columns.EMBEDDINGS])
        return {**out, Columns.VF_PREDS: values}

    def actions(self, out: dict[str, Any], lanes) -> np.ndarray:
        import torch
        from ray.rllib.core.columns import Columns

        logits = out[Columns.ACTION_DIST_INPUTS][:, 0]
        if self.explore:
            probs = torch.softmax(logits, -1)
            return torch.multinomial(probs, 1, generator=self.generator)[:, 0].numpy()
        return logits.argmax(-1).numpy()

    def begin(self, lane: int, episode: int) -> None:
        keys = ("rewards", "alpha", "mu", "values", "latents", "features", "frames")
        self.steps[lane] = {key: [] for key in keys}

    def step(self, lane, row, out, obs, reward, info) -> None:
        from ray.rllib.core.columns import Columns

        from dve_rllib.models.columns import DVEColumns

        steps, embeddings = self.steps[lane], out[Columns.EMBEDDINGS]
        steps["rewards"].append(float(reward))
        steps["alpha"].append(out[DVEColumns.ALPHA][row, 0].numpy())
        steps["mu"].append(out[DVEColumns.MU][row, 0].numpy())
        steps["values"].append(float(out[Columns.VF_PREDS][row, 0]))
        steps["latents"].append(embeddings["latent"][row, 0].numpy())
        steps["features"].append(embeddings["features"][row, 0].numpy())
        if self.record_frames:
            steps["frames"].append(obs.copy())

    def end(self, lane: int, info: dict[str, Any]) -> EpisodeRecord:
        steps = self.steps[lane]
        solved = info.get("prev_level_complete")
        return EpisodeRecord(
            level_seed=int(info["level_seed"]),
            rewards=np.asarray(steps["rewards"], dtype=np.float32),
            alpha=np.stack(steps["alpha"]),
            mu=np.stack(steps["mu"]),
            values=np.asarray(steps["values"], dtype=np.float32),
            latents=np.stack(steps["latents"]),
            features=np.stack(steps["features"]),
            frames=np.stack(steps["frames"]) if self.record_frames else None,
            solved=None if solved is None else bool(solved),
        )


def play_procgen_episodes(
    agent: Agent,
    env_config: dict[str, Any],
    num_episodes: int,
    *,
    explore: bool = True,
    record_frames: bool = False,
    num_envs: int = 8,
    seed: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[EpisodeRecord]:
    """Plays ``num_episodes`` full episodes with the agent's module on ``num_envs`` games.

    Each game plays a fixed share of the episodes (``dve_rllib.rollouts.play_episodes``).
    ``explore`` samples actions from the policy (as in training and in the
    paper's evaluation); False takes the most likely action. ``seed`` seeds the
    level sequence and the actions.
    """
    require_positive(num_episodes=num_episodes, num_envs=num_envs)
    num_envs = min(num_envs, num_episodes)
    try:
        env = ProcgenVectorEnv({**env_config, "num_envs": num_envs})
    except ValueError as err:
        raise AnalysisError(f"env_config {env_config}: {err}") from None
    recorder = ProcgenRecorder(num_envs, explore=explore, record_frames=record_frames, seed=seed)
    try:
        return play_episodes(
            agent.module, env, num_episodes, recorder, seed=seed, progress=progress
        )
    finally:
        env.close()
