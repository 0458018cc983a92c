"""Load a trained DVEPPO agent from a checkpoint and play ProcGen episodes with it.

Shared by the evaluation and the analyses of DVEPPO agents: they need, per step,
more than RLlib's env runners report (the attention alpha, the hypotheses
mu, the value, the LSTM latent, the CNN features, optionally the frame), so
episodes are played here with the full module (critic included) directly.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dve_rllib.analysis.errors import AnalysisError, require_positive

#: The level sets of a DVEPPO agent: its training levels, or the disjoint unseen test levels.
LEVEL_SETS = ("train", "test")


def level_env_config(agent_env_config: dict[str, Any], levels: str) -> dict[str, Any]:
    """The agent's training env_config restricted to its ``levels``, "train" or "test"."""
    from dve_rllib.procgen.env import evaluation_env_config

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
class Agent:
    """A trained module (with its critic) and the training config it came from."""

    module: Any  # dve_rllib.models.actor_critic.ActorCriticRLModule
    config: dict[str, Any]
    checkpoint: Path

    @property
    def env_config(self) -> dict[str, Any]:
        return dict(self.config.get("env_config") or {})

    @property
    def num_heads(self) -> int:
        return self.module._value_head.num_heads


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


def load_agent(checkpoint: str | os.PathLike) -> Agent:
    """Loads the learner's module and the config of an RLlib DVEPPO checkpoint.

    Raises AnalysisError naming the path for a missing path, a directory that
    is not an RLlib algorithm checkpoint, and a checkpoint of another kind
    (another algorithm or module).
    """
    from ray.rllib.core.rl_module.rl_module import RLModule

    from dve_rllib.checkpoint.loading import read_checkpoint
    from dve_rllib.models.actor_critic import ActorCriticRLModule

    info = read_checkpoint(checkpoint)
    if not info.is_dveppo:
        raise AnalysisError(
            f"{info.path}: checkpoint of the wrong kind: a {info.algorithm} checkpoint, not DVEPPO"
        )
    if not info.module_dir.is_dir():
        raise AnalysisError(
            f"{info.path}: not a single-agent DVEPPO checkpoint: no module at "
            f"{info.module_dir.relative_to(info.path)}"
        )
    module = RLModule.from_checkpoint(info.module_dir)
    if not isinstance(module, ActorCriticRLModule):
        raise AnalysisError(
            f"{info.path}: checkpoint of the wrong kind: its module is {type(module).__name__}, "
            "not dve_rllib's ActorCriticRLModule"
        )
    module.eval()
    return Agent(module=module, config=info.config, checkpoint=info.path)


@dataclass
class _Slot:
    """Bookkeeping for one sub-env: episodes still to play and the open episode."""

    quota: int
    steps: dict[str, list] = field(default_factory=dict)

    def clear(self) -> None:
        self.steps = {
            key: [] for key in ("rewards", "alpha", "mu", "values", "latents", "features", "frames")
        }


def play_episodes(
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
    """Plays ``num_episodes`` full episodes with the agent's module.

    Each of ``num_envs`` parallel games plays a fixed share of the episodes
    (not "the first N to finish", which would favour short episodes).
    ``explore`` samples actions from the policy (as in training and in the
    paper's evaluation); False takes the most likely action.
    """
    import torch
    from ray.rllib.core.columns import Columns

    from dve_rllib.models.columns import DVEColumns
    from dve_rllib.procgen.env import ProcgenVectorEnv

    require_positive(num_episodes=num_episodes, num_envs=num_envs)
    num_envs = min(num_envs, num_episodes)
    quotas = [
        num_episodes // num_envs + (1 if i < num_episodes % num_envs else 0)
        for i in range(num_envs)
    ]
    slots = [_Slot(quota=q) for q in quotas]
    for slot in slots:
        slot.clear()
    try:
        env = ProcgenVectorEnv({**env_config, "num_envs": num_envs})
    except ValueError as err:
        raise AnalysisError(f"env_config {env_config}: {err}") from None
    module = agent.module
    generator = torch.Generator().manual_seed(0 if seed is None else seed)
    records: list[EpisodeRecord] = []
    try:
        obs, infos = env.reset(seed=seed)
        initial = module.get_initial_state()
        state = {k: torch.from_numpy(np.stack([v] * num_envs)) for k, v in initial.items()}
        just_reset = np.zeros(num_envs, dtype=bool)  # this step is an autoreset step
        while len(records) < num_episodes:
            with torch.no_grad():
                batch = {Columns.OBS: torch.from_numpy(obs).unsqueeze(1), Columns.STATE_IN: state}
                out = module.forward_train(batch)
                logits = out[Columns.ACTION_DIST_INPUTS][:, 0]
                if explore:
                    actions = torch.multinomial(torch.softmax(logits, -1), 1, generator=generator)[
                        :, 0
                    ]
                else:
                    actions = logits.argmax(-1)
                values = module.compute_values(batch, embeddings=out[Columns.EMBEDDINGS])[:, 0]
            next_obs, rewards, terminated, truncated, infos = env.step(actions.numpy())
            done = terminated | truncated
            for i, slot in enumerate(slots):
                if just_reset[i] or slot.quota == 0:
                    continue
                steps = slot.steps
                steps["rewards"].append(float(rewards[i]))
                steps["alpha"].append(out[DVEColumns.ALPHA][i, 0].numpy())
                steps["mu"].append(out[DVEColumns.MU][i, 0].numpy())
                steps["values"].append(float(values[i]))
                steps["latents"].append(out[Columns.EMBEDDINGS]["latent"][i, 0].numpy())
                steps["features"].append(out[Columns.EMBEDDINGS]["features"][i, 0].numpy())
                if record_frames:
                    steps["frames"].append(obs[i].copy())
                if done[i]:
                    records.append(_finish(slot, infos, i, record_frames))
                    slot.quota -= 1
                    slot.clear()
                    if progress is not None:
                        progress(len(records), num_episodes)
            state = out[Columns.STATE_OUT]
            # After an autoreset step the sub-env shows a new episode's first
            # frame: its LSTM starts from the initial state again.
            for i in np.flatnonzero(just_reset):
                for key, value in initial.items():
                    state[key][i] = torch.from_numpy(value)
            just_reset = done
            obs = next_obs
    finally:
        env.close()
    return records


def _finish(slot: _Slot, infos: dict[str, Any], index: int, record_frames: bool) -> EpisodeRecord:
    steps = slot.steps
    solved = infos.get("prev_level_complete")
    return EpisodeRecord(
        level_seed=int(infos["level_seed"][index]),
        rewards=np.asarray(steps["rewards"], dtype=np.float32),
        alpha=np.stack(steps["alpha"]),
        mu=np.stack(steps["mu"]),
        values=np.asarray(steps["values"], dtype=np.float32),
        latents=np.stack(steps["latents"]),
        features=np.stack(steps["features"]),
        frames=np.stack(steps["frames"]) if record_frames else None,
        solved=None if solved is None else bool(solved[index]),
    )
