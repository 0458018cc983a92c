"""The implicit state-space decomposition of a Sparse DVE agent (paper sec. 8.1).

A Sparse DVE agent's attention alpha assigns each (state, trajectory) pair
to one value cluster. :func:`decompose` (``rllib analyze decompose``) plays
episodes, assigns every step to the head with the largest alpha_i (the sets
S_i of the paper) and writes:

- ``decomposition.json``: the share of steps per head, the mean confusion
  delta = 1 / (N_b sum_i alpha_i^2) (1/N_b = fully sparse, 1 = uniform), the
  mean alpha per head and the head usage per level;
- ``decomposition_tsne.png``: t-SNE of the LSTM latents (the paper's
  embedding), coloured by head, on a random subsample of the steps;
- ``frames_head_<i>.png``: a grid of frames per head, sampled among the
  head's most confident steps, for reading off the "skills" of each cluster
  by eye as the paper does (Fig. 4).

The decomposition needs a DVE critic with N_b >= 2 heads: a scalar critic
(the PPO baseline) assigns everything to its one head, so it is refused.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dve_rllib.analysis.errors import AnalysisError, require_positive
from dve_rllib.analysis.outputs import check_out_dir, figure_png, json_bytes, write_files
from dve_rllib.analysis.threads import single_threaded

if TYPE_CHECKING:
    from dve_rllib.rollouts import Agent

#: A head's frame grid samples its grid x grid frames among its
#: CONFIDENT_POOL x grid^2 most confident steps: the very top steps tend to
#: come from a few stretches of one episode and would show near-copies.
CONFIDENT_POOL = 4
#: t-SNE's usual perplexity, lowered for small samples (it must stay below N).
TSNE_PERPLEXITY = 30.0
MIN_TSNE_POINTS = 4


def decompose(
    checkpoint: str | os.PathLike,
    out: str | os.PathLike,
    *,
    episodes: int = 20,
    levels: str = "train",
    explore: bool = True,
    num_envs: int = 8,
    tsne_points: int = 3000,
    grid: int = 8,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
    log: Callable[[str], None] | None = None,
) -> tuple[dict[str, Any], list[Path]]:
    """The decomposition of a DVEPPO agent with N_b >= 2 heads; writes the files listed above.

    Plays ``episodes`` episodes (``num_envs`` games in parallel) on the
    agent's training or unseen test ``levels`` ("train" or "test"), sampling
    actions if ``explore`` else taking the most likely one; the t-SNE shows
    ``tsne_points`` steps, each head's grid ``grid`` x ``grid`` frames.
    ``seed`` seeds the levels, actions and subsamples. ``progress(done,
    total)`` is called after each episode, ``log`` with a line before the
    t-SNE. Returns the JSON report and the written paths.
    """
    from dve_rllib.analysis.figures import frame_grid, frame_grid_png, tsne_figure
    from dve_rllib.procgen.evaluate import level_env_config, play_procgen_episodes
    from dve_rllib.rollouts import load_agent

    require_positive(episodes=episodes, num_envs=num_envs, tsne_points=tsne_points, grid=grid)
    check_out_dir(out)
    agent = load_agent(checkpoint)
    require_dve_heads(agent)
    env_config = level_env_config(agent.env_config, levels)
    records = play_procgen_episodes(
        agent,
        env_config,
        episodes,
        explore=explore,
        record_frames=True,
        num_envs=num_envs,
        seed=seed,
        progress=progress,
    )
    alpha = np.concatenate([r.alpha for r in records]).astype(np.float64)
    level_seeds = np.concatenate([np.full(r.length, r.level_seed) for r in records])
    stats = head_statistics(alpha, level_seeds)

    if log is not None:
        log(f"t-SNE of {min(tsne_points, len(alpha))} of {len(alpha)} steps ...")
    latents = np.concatenate([r.latents for r in records])
    indices, coordinates, perplexity = tsne_embedding(latents, tsne_points, seed)
    files = {
        "decomposition_tsne.png": figure_png(
            tsne_figure(coordinates, alpha[indices].argmax(axis=1), agent.num_heads)
        )
    }

    frames = np.concatenate([r.frames for r in records])
    rng = np.random.default_rng(seed)
    grids: dict[str, Any] = {}
    for head in range(agent.num_heads):
        chosen = confident_steps(alpha, head, grid**2, rng)
        if len(chosen) == 0:
            grids[str(head)] = None
            continue
        name = f"frames_head_{head}.png"
        min_alpha = float(alpha[chosen, head].min())
        title = f"head {head}: {len(chosen)} of {stats['steps_per_head'][head]} steps, alpha >= {min_alpha:.2f}"
        files[name] = frame_grid_png(frame_grid(frames[chosen], grid), title)
        grids[str(head)] = {"file": name, "frames": len(chosen), "min_alpha": min_alpha}

    report = {
        "checkpoint": str(agent.checkpoint),
        "levels": levels,
        "env_config": env_config,
        "explore": explore,
        "episodes": len(records),
        "num_heads": agent.num_heads,
        **stats,
        "tsne": {
            "file": "decomposition_tsne.png",
            "points": len(indices),
            "perplexity": perplexity,
        },
        "frame_grids": grids,
    }
    files["decomposition.json"] = json_bytes(report)
    return report, write_files(out, files)


def require_dve_heads(agent: Agent) -> None:
    """AnalysisError unless the agent's critic has N_b >= 2 value heads."""
    if agent.num_heads < 2:
        raise AnalysisError(
            f"{agent.checkpoint}: the critic has {agent.num_heads} value head (a scalar critic), "
            "so there is no decomposition; give a DVE / Sparse DVE checkpoint (num_heads >= 2)"
        )


def head_statistics(alpha: np.ndarray, level_seeds: np.ndarray) -> dict[str, Any]:
    """Per-step assignment to argmax_i alpha_i and what it adds up to.

    ``alpha`` [N, N_b] over all played steps, ``level_seeds`` [N]. Shares are
    fractions of the steps (each sums to 1 over the heads).
    """
    import torch

    from dve_rllib.losses import confusion

    num_steps, num_heads = alpha.shape
    assignment = alpha.argmax(axis=1)
    steps_per_head = np.bincount(assignment, minlength=num_heads)
    per_level = {}
    for seed in np.unique(level_seeds):
        on_level = level_seeds == seed
        counts = np.bincount(assignment[on_level], minlength=num_heads)
        per_level[str(int(seed))] = {
            "steps": int(on_level.sum()),
            "share_per_head": (counts / on_level.sum()).tolist(),
        }
    return {
        "steps": int(num_steps),
        "steps_per_head": steps_per_head.tolist(),
        "share_per_head": (steps_per_head / num_steps).tolist(),
        "mean_confusion": float(confusion(torch.from_numpy(alpha)).mean()),
        "mean_alpha_per_head": alpha.mean(axis=0).tolist(),
        "per_level": per_level,
    }


def confident_steps(
    alpha: np.ndarray, head: int, count: int, rng: np.random.Generator
) -> np.ndarray:
    """``count`` steps assigned to ``head``, drawn among its most confident ones.

    The candidates are the CONFIDENT_POOL * count steps of the head (argmax)
    with the largest alpha_head; returned most confident first.
    """
    mine = np.flatnonzero(alpha.argmax(axis=1) == head)
    ranked = mine[np.argsort(-alpha[mine, head], kind="stable")]
    candidates = ranked[: CONFIDENT_POOL * count]
    chosen = rng.choice(len(candidates), size=min(count, len(candidates)), replace=False)
    return candidates[np.sort(chosen)]


def tsne_embedding(
    latents: np.ndarray, max_points: int, seed: int
) -> tuple[np.ndarray, np.ndarray, float]:
    """t-SNE of a random subsample of the latents: (indices [n], coordinates [n, 2], perplexity)."""
    from sklearn.manifold import TSNE

    if len(latents) < MIN_TSNE_POINTS:
        raise AnalysisError(f"too few steps for a t-SNE: {len(latents)} (need {MIN_TSNE_POINTS})")
    rng = np.random.default_rng(seed)
    indices = np.sort(rng.choice(len(latents), size=min(max_points, len(latents)), replace=False))
    perplexity = min(TSNE_PERPLEXITY, (len(indices) - 1) / 3)
    tsne = TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed)
    with single_threaded():
        coordinates = tsne.fit_transform(latents[indices].astype(np.float64))
    return indices, coordinates, perplexity
