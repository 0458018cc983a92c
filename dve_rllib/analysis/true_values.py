"""True per-level values V(s_j, M_i) from per-level fine-tuned critic heads, and their file.

:func:`estimate_true_values` (``rllib analyze true-values``, the paper's
supp. "True Value Function"): for each of K training levels a copy of the
trained module, frozen except the critic head, is fine-tuned on that level
alone; every head i then values J states s_j drawn from all K levels, giving
the [K levels x J states] matrix written as ``true_values.npz``
(:data:`TRUE_VALUES_ARRAYS`). The exact readings: docs/analyses.md.
"""

from __future__ import annotations

import copy
import io
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dve_rllib.analysis.errors import AnalysisError, require_positive
from dve_rllib.analysis.outputs import check_out_dir, figure_png, json_bytes, write_files
from dve_rllib.analysis.threads import single_threaded

if TYPE_CHECKING:
    import torch

    from dve_rllib.procgen.evaluate import EpisodeRecord
    from dve_rllib.rollouts import Agent

#: The arrays of a true-values file (``rllib analyze true-values``), all required.
TRUE_VALUES_ARRAYS: tuple[str, ...] = (
    "true_values",  # [K, J] float32: V(s_j, M_i), row i = fine-tuned head of level i
    "level_seeds",  # [K] int64: the level seed of each row
    "state_ids",  # [J] int64: index of each state in the pool arrays
    "critic_values",  # [J] float32: the trained critic's V_hat(s_j)
    "features",  # [J, F] float32: the states' CNN features phi(s_j)
    "state_frames",  # [J, H, W, C] uint8: the states' frames
    "pool_features",  # [P, F] float32: CNN features of every played step
    "pool_critic_values",  # [P] float32: V_hat of every played step
    "pool_level_seeds",  # [P] int64: level seed of every played step
    "pool_episode_ids",  # [P] int64: episode of every played step
)

#: The files :func:`estimate_true_values` writes into its output directory.
OUTPUT_FILES = ("true_values.npz", "true_values.json", "true_values.png")


# --------------------------------------------------------------------------
# Estimating the values
# --------------------------------------------------------------------------


def estimate_true_values(
    checkpoint: str | os.PathLike,
    out: str | os.PathLike,
    *,
    levels: int = 50,
    states: int = 1000,
    episodes_per_level: int = 4,
    steps: int = 500,
    lr: float = 1e-3,
    num_envs: int = 8,
    seed: int = 0,
    log: Callable[[str], None] | None = None,
) -> tuple[dict[str, Any], list[Path]]:
    """V(s_j, M_i) for ``levels`` training levels x ``states`` states of a DVEPPO checkpoint.

    Plays ``episodes_per_level`` episodes per level (``num_envs`` games in
    parallel), fine-tunes one critic head per level with ``steps`` Adam steps
    of learning rate ``lr`` and writes :data:`OUTPUT_FILES` into ``out``;
    ``seed`` seeds the level choice, the actions and the state sample.
    Returns the JSON summary and the written paths. ``log`` gets a line
    before the long part. AnalysisError (naming the argument or path) for
    bad input, before anything is played where it can be told beforehand.
    """
    from dve_rllib.rollouts import load_agent

    require_positive(
        levels=levels,
        states=states,
        episodes_per_level=episodes_per_level,
        steps=steps,
        num_envs=num_envs,
    )
    if not lr > 0:
        raise AnalysisError(f"lr must be > 0, got {lr}")
    check_out_dir(out)
    agent = load_agent(checkpoint)
    seeds = training_level_seeds(agent.env_config, levels, np.random.default_rng(seed))
    if log is not None:
        log(
            f"true values of {agent.checkpoint}: {levels} levels x {states} states, "
            f"{episodes_per_level} episodes and {steps} fine-tuning steps per level"
        )
    arrays, summary = compute_true_values(
        agent,
        seeds,
        states=states,
        episodes_per_level=episodes_per_level,
        steps=steps,
        lr=lr,
        num_envs=num_envs,
        seed=seed,
    )
    report = {
        "checkpoint": str(agent.checkpoint),
        "env_config": agent.env_config,
        "num_heads": agent.num_heads,
        "episodes_per_level": episodes_per_level,
        "fine_tune_steps": steps,
        "lr": lr,
        "seed": seed,
        "level_seeds": seeds,
        **summary,
    }
    from dve_rllib.analysis.figures import true_values_heatmap

    npz, summary_file, heatmap = OUTPUT_FILES
    written = write_files(
        out,
        {
            npz: true_values_bytes(arrays),
            summary_file: json_bytes(report),
            heatmap: figure_png(true_values_heatmap(arrays)),
        },
    )
    return report, written


def discounted_returns(rewards: np.ndarray, gamma: float, bootstrap: float = 0.0) -> np.ndarray:
    """G_t = sum_{k >= t} gamma^(k-t) r_k + gamma^(T-t) * bootstrap, for t in [0, T)."""
    returns = np.empty(len(rewards), dtype=np.float64)
    running = float(bootstrap)
    for t in range(len(rewards) - 1, -1, -1):
        running = float(rewards[t]) + gamma * running
        returns[t] = running
    return returns


def is_truncated(record: EpisodeRecord, time_limit: int) -> bool:
    """procgen's rule (docs/procgen_env.md): ended at the time limit without solving the level."""
    return record.length >= time_limit and not record.solved


def value_targets(record: EpisodeRecord, gamma: float, time_limit: int) -> np.ndarray:
    """Discounted returns of one episode, bootstrapped where it was truncated.

    A truncated episode bootstraps from the trained critic's value of its last
    step (procgen shows no frame after the last action; the training uses the
    same convention), a terminated one from 0.
    """
    bootstrap = float(record.values[-1]) if is_truncated(record, time_limit) else 0.0
    return discounted_returns(record.rewards, gamma, bootstrap)


def fine_tune_value_head(
    module: Any,
    embeddings: dict[str, torch.Tensor],
    targets: torch.Tensor,
    *,
    steps: int,
    lr: float,
) -> tuple[Any, float, float]:
    """A copy of ``module`` with only its critic head (``_value_head``) fitted to ``targets``.

    ``embeddings`` are the head's inputs ({"features", "latent"}, [N, dim]) as
    the frozen rest of the network computes them. Full-batch Adam on the mean
    squared value error, ``steps`` steps from the trained head's weights. The
    original module is left untouched. Returns (copy, MSE before, MSE after).
    """
    import torch

    tuned = copy.deepcopy(module)
    for parameter in tuned.parameters():
        parameter.requires_grad_(False)
    head_parameters = list(tuned._value_head.parameters())
    for parameter in head_parameters:
        parameter.requires_grad_(True)
    optimizer = torch.optim.Adam(head_parameters, lr=lr)

    def loss() -> torch.Tensor:
        return torch.mean((tuned.compute_values({}, embeddings=embeddings) - targets) ** 2)

    with single_threaded():
        with torch.no_grad():
            before = float(loss())
        for _ in range(steps):
            optimizer.zero_grad()
            value_loss = loss()
            value_loss.backward()
            optimizer.step()
        with torch.no_grad():
            after = float(loss())
    for parameter in head_parameters:
        parameter.requires_grad_(False)
    return tuned, before, after


def training_level_seeds(
    env_config: dict[str, Any], count: int, rng: np.random.Generator
) -> list[int]:
    """``count`` distinct level seeds drawn at random from the agent's training levels.

    Training levels are [start_level, start_level + num_levels); num_levels = 0
    (unlimited) draws from every seed below 2^31 - 1.
    """
    num_levels = int(env_config.get("num_levels") or 0)
    start = int(env_config.get("start_level") or 0) if num_levels else 0
    available = num_levels or 2**31 - 1
    if count > available:
        raise AnalysisError(
            f"levels {count}: too few levels: the agent trained on {num_levels} levels "
            f"(seeds {start}..{start + num_levels - 1})"
        )
    return sorted(int(start + seed) for seed in rng.choice(available, size=count, replace=False))


def single_level_env_config(env_config: dict[str, Any], level_seed: int) -> dict[str, Any]:
    """The agent's env_config restricted to one level (the MDP M_i)."""
    dropped = ("num_envs", "level_split", "test_num_levels", "rand_seed")
    return {
        **{k: v for k, v in env_config.items() if k not in dropped},
        "num_levels": 1,
        "start_level": int(level_seed),
    }


def level_time_limit(env_config: dict[str, Any]) -> int:
    """The step limit of the agent's game (to tell truncated from terminated episodes)."""
    from dve_rllib.procgen.env import procgen_time_limit

    mode = env_config.get("distribution_mode")
    return procgen_time_limit(
        env_config["env_name"], **({"distribution_mode": mode} if mode else {})
    )


@dataclass
class _Pool:
    """Every played step of every level, step-aligned arrays, grown level by level."""

    latents: list[np.ndarray] = field(default_factory=list)
    features: list[np.ndarray] = field(default_factory=list)
    critic_values: list[np.ndarray] = field(default_factory=list)
    targets: list[np.ndarray] = field(default_factory=list)
    level_seeds: list[np.ndarray] = field(default_factory=list)
    episode_ids: list[np.ndarray] = field(default_factory=list)
    size: int = 0

    def add(self, record: EpisodeRecord, targets: np.ndarray, episode_id: int) -> None:
        self.latents.append(record.latents)
        self.features.append(record.features)
        self.critic_values.append(record.values)
        self.targets.append(targets.astype(np.float32))
        self.level_seeds.append(np.full(record.length, record.level_seed, dtype=np.int64))
        self.episode_ids.append(np.full(record.length, episode_id, dtype=np.int64))
        self.size += record.length

    def array(self, name: str) -> np.ndarray:
        return np.concatenate(getattr(self, name))


def _sampling_quota(remaining: int, levels_left: int) -> int:
    """States to draw from the next level: an even share of what is still missing.

    A level with fewer steps than its share passes the deficit on to the
    levels after it, so the J states spread as evenly over the levels as
    their episodes allow.
    """
    return math.ceil(remaining / levels_left)


def compute_true_values(
    agent: Agent,
    level_seeds: list[int],
    *,
    states: int,
    episodes_per_level: int,
    steps: int,
    lr: float,
    num_envs: int,
    seed: int,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Plays, samples states, fine-tunes one head per level; returns (npz arrays, summary)."""
    import torch
    from tqdm import tqdm

    from dve_rllib.procgen.evaluate import play_procgen_episodes

    env_config = agent.env_config
    gamma = float(agent.config["gamma"])
    time_limit = level_time_limit(env_config)
    rng = np.random.default_rng(seed)
    pool = _Pool()
    state_ids: list[np.ndarray] = []
    state_frames: list[np.ndarray] = []
    per_level: list[dict[str, Any]] = []
    episode_id = 0
    with tqdm(total=len(level_seeds) * episodes_per_level, desc="playing", unit="episode") as bar:
        for index, level_seed in enumerate(level_seeds):
            records = play_procgen_episodes(
                agent,
                single_level_env_config(env_config, level_seed),
                episodes_per_level,
                record_frames=True,
                num_envs=min(num_envs, episodes_per_level),
                seed=seed + index,
                progress=lambda done, total: bar.update(1),
            )
            played = {record.level_seed for record in records} - {level_seed}
            if played:
                raise AnalysisError(
                    f"level {level_seed}: episodes ended on level(s) {sorted(played)}; true values "
                    "need one level per episode (the agent's env_config has use_sequential_levels?)"
                )
            start = pool.size
            for record in records:
                pool.add(record, value_targets(record, gamma, time_limit), episode_id)
                episode_id += 1
            frames = np.concatenate([record.frames for record in records])
            remaining = states - sum(len(ids) for ids in state_ids)
            quota = min(_sampling_quota(remaining, len(level_seeds) - index), len(frames))
            chosen = np.sort(rng.choice(len(frames), size=quota, replace=False))
            state_ids.append(start + chosen)
            state_frames.append(frames[chosen])
            per_level.append(
                {
                    "level_seed": level_seed,
                    "episodes": len(records),
                    "steps": int(sum(r.length for r in records)),
                    "truncated_episodes": int(sum(is_truncated(r, time_limit) for r in records)),
                    "mean_total_reward": float(np.mean([r.total_reward for r in records])),
                    "states_sampled": int(quota),
                }
            )
    ids = np.concatenate(state_ids)
    if len(ids) < states:
        raise AnalysisError(
            f"states {states}: too few states: the {len(level_seeds) * episodes_per_level} "
            f"episodes have {pool.size} steps in all, {len(ids)} could be drawn spread over the "
            "levels; lower states or raise episodes_per_level"
        )

    latents = torch.from_numpy(pool.array("latents"))
    features = torch.from_numpy(pool.array("features"))
    targets = torch.from_numpy(pool.array("targets"))
    pool_levels = pool.array("level_seeds")
    state_embeddings = {"features": features[ids], "latent": latents[ids]}
    true_values = np.empty((len(level_seeds), len(ids)), dtype=np.float32)
    for index, level_seed in enumerate(tqdm(level_seeds, desc="fine-tuning heads", unit="level")):
        on_level = torch.from_numpy(np.flatnonzero(pool_levels == level_seed))
        tuned, before, after = fine_tune_value_head(
            agent.module,
            {"features": features[on_level], "latent": latents[on_level]},
            targets[on_level],
            steps=steps,
            lr=lr,
        )
        with torch.no_grad():
            true_values[index] = tuned.compute_values({}, embeddings=state_embeddings).numpy()
        per_level[index].update(fine_tune_mse_before=before, fine_tune_mse_after=after)

    pool_critic = pool.array("critic_values").astype(np.float32)
    arrays = {
        "true_values": true_values,
        "level_seeds": np.asarray(level_seeds, dtype=np.int64),
        "state_ids": ids.astype(np.int64),
        "critic_values": pool_critic[ids],
        "features": features[ids].numpy(),
        "state_frames": np.concatenate(state_frames),
        "pool_features": features.numpy(),
        "pool_critic_values": pool_critic,
        "pool_level_seeds": pool_levels,
        "pool_episode_ids": pool.array("episode_ids"),
    }
    spread = true_values.std(axis=0)
    summary = {
        "gamma": gamma,
        "time_limit": time_limit,
        "shape": list(true_values.shape),
        "pool_steps": pool.size,
        "mean_std_over_levels": float(spread.mean()),
        "mean_abs_critic_minus_level_mean": float(
            np.abs(arrays["critic_values"] - true_values.mean(axis=0)).mean()
        ),
        "per_level": per_level,
    }
    return arrays, summary


# --------------------------------------------------------------------------
# The true-values file
# --------------------------------------------------------------------------


@dataclass
class TrueValues:
    """A loaded true-values file; see :data:`TRUE_VALUES_ARRAYS` for the arrays."""

    path: Path
    arrays: dict[str, np.ndarray]

    @property
    def true_values(self) -> np.ndarray:
        return self.arrays["true_values"]

    @property
    def num_levels(self) -> int:
        return int(self.true_values.shape[0])

    @property
    def num_states(self) -> int:
        return int(self.true_values.shape[1])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]


def true_values_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """A true-values file's bytes: the arrays in a compressed NumPy ``.npz`` archive."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return buffer.getvalue()


def load_true_values(path: str | os.PathLike) -> TrueValues:
    """Reads and checks a true-values file; AnalysisError names the path and what is wrong."""
    path = Path(path)
    if not path.exists():
        raise AnalysisError(f"{path}: no such file")
    if path.is_dir():
        raise AnalysisError(f"{path}: is a directory, not a true-values .npz file")
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except (OSError, ValueError, EOFError) as err:
        raise AnalysisError(
            f"{path}: not a true-values file (not a NumPy .npz archive: {err})"
        ) from None
    missing = [name for name in TRUE_VALUES_ARRAYS if name not in arrays]
    if missing:
        raise AnalysisError(
            f"{path}: not a true-values file: missing arrays {', '.join(missing)} "
            "(write one with `rllib analyze true-values`)"
        )
    _check_shapes(path, arrays)
    return TrueValues(path=path, arrays=arrays)


def _check_shapes(path: Path, arrays: dict[str, np.ndarray]) -> None:
    values = arrays["true_values"]
    if values.ndim != 2 or values.size == 0:
        raise AnalysisError(
            f"{path}: true_values must be a non-empty [levels, states] matrix, got shape {values.shape}"
        )
    levels, states = values.shape
    pool = len(arrays["pool_features"])
    expected = {
        "level_seeds": levels,
        "state_ids": states,
        "critic_values": states,
        "features": states,
        "state_frames": states,
        "pool_critic_values": pool,
        "pool_level_seeds": pool,
        "pool_episode_ids": pool,
    }
    wrong = [
        f"{name} has {len(arrays[name])}" for name, n in expected.items() if len(arrays[name]) != n
    ]
    if wrong:
        raise AnalysisError(
            f"{path}: inconsistent arrays: true_values is {levels} levels x {states} states and "
            f"the pool has {pool} steps, but {', '.join(wrong)}"
        )
    ids = arrays["state_ids"]
    if ids.min() < 0 or ids.max() >= pool:
        raise AnalysisError(
            f"{path}: inconsistent arrays: state_ids must index the {pool} pool steps"
        )
