"""``rllib analyze decompose CHECKPOINT``: the implicit state-space decomposition (paper sec. 8.1).

A Sparse DVE agent's attention alpha assigns each (state, trajectory) pair
to one value cluster. This command plays episodes, assigns every step to the
head with the largest alpha_i (the sets S_i of the paper) and writes:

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

import argparse
import io
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dve_rllib.analysis import AnalysisError
from dve_rllib.analysis.value_clusters import (
    check_out_dir,
    figure_png,
    json_bytes,
    require_positive,
    single_threaded,
    write_outputs,
)

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from dve_rllib.analysis.rollouts import Agent

#: A head's frame grid samples its grid x grid frames among its
#: CONFIDENT_POOL x grid^2 most confident steps: the very top steps tend to
#: come from a few stretches of one episode and would show near-copies.
CONFIDENT_POOL = 4
#: t-SNE's usual perplexity, lowered for small samples (it must stay below N).
TSNE_PERPLEXITY = 30.0
MIN_TSNE_POINTS = 4
GRID_PAD = 2
GRID_HEADER = 18


def add_analyze_command(commands: argparse._SubParsersAction) -> None:
    """Adds ``decompose`` to the ``rllib analyze`` commands."""
    parser = commands.add_parser(
        "decompose",
        help="state-space decomposition of a Sparse DVE agent: steps per head, t-SNE, frames per head",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "checkpoint", help="a checkpoint_NNNNNN directory of a DVEPPO trial (N_b >= 2)"
    )
    parser.add_argument("--episodes", type=int, default=20, help="episodes to play (default 20)")
    parser.add_argument(
        "--levels",
        choices=("train", "test"),
        default="train",
        help="the agent's training levels (default) or the disjoint unseen test levels",
    )
    parser.add_argument(
        "--deterministic", action="store_true", help="greedy actions instead of sampling"
    )
    parser.add_argument(
        "--num-envs", type=int, default=8, help="games played in parallel (default 8)"
    )
    parser.add_argument(
        "--tsne-points", type=int, default=3000, help="steps in the t-SNE (default 3000)"
    )
    parser.add_argument(
        "--grid", type=int, default=8, help="frames per side of each head's grid (default 8)"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the levels, actions and subsamples"
    )
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.set_defaults(func=run)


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


def frame_grid(frames: np.ndarray, columns: int) -> np.ndarray:
    """[n, H, W, C] uint8 frames as one image, ``columns`` per row, white gaps between."""
    count, height, width, channels = frames.shape
    rows = -(-count // columns)
    cell_h, cell_w = height + GRID_PAD, width + GRID_PAD
    grid = np.full((rows * cell_h + GRID_PAD, columns * cell_w + GRID_PAD, channels), 255, np.uint8)
    for index, frame in enumerate(frames):
        top = GRID_PAD + (index // columns) * cell_h
        left = GRID_PAD + (index % columns) * cell_w
        grid[top : top + height, left : left + width] = frame
    return grid


def _grid_png(grid: np.ndarray, title: str) -> bytes:
    from PIL import Image, ImageDraw

    image = Image.new("RGB", (grid.shape[1], grid.shape[0] + GRID_HEADER), (255, 255, 255))
    image.paste(Image.fromarray(grid), (0, GRID_HEADER))
    ImageDraw.Draw(image).text((GRID_PAD, 3), title, fill=(0, 0, 0))
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return buffer.getvalue()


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


def _tsne_figure(coordinates: np.ndarray, heads: np.ndarray, num_heads: int) -> Figure:
    from matplotlib.figure import Figure

    figure = Figure(figsize=(7, 6), layout="constrained")
    axes = figure.add_subplot()
    for head in range(num_heads):
        mine = heads == head
        axes.scatter(
            coordinates[mine, 0],
            coordinates[mine, 1],
            s=4,
            alpha=0.6,
            label=f"head {head} ({mine.sum()})",
        )
    axes.set_title(f"t-SNE of LSTM latents, {len(heads)} steps, coloured by argmax alpha")
    axes.set_xticks([])
    axes.set_yticks([])
    axes.legend(markerscale=3, fontsize=8)
    return figure


def run(args: argparse.Namespace) -> int:
    """``rllib analyze decompose``: writes the JSON, the t-SNE and one frame grid per used head."""
    from tqdm import tqdm

    from dve_rllib.analysis.evaluate import level_env_config
    from dve_rllib.analysis.rollouts import load_agent, play_episodes

    require_positive(args, "episodes", "num_envs", "tsne_points", "grid")
    check_out_dir(args.out)
    agent = load_agent(args.checkpoint)
    require_dve_heads(agent)
    env_config = level_env_config(agent.env_config, args.levels)
    with tqdm(total=args.episodes, desc="playing", unit="episode") as bar:
        records = play_episodes(
            agent,
            env_config,
            args.episodes,
            explore=not args.deterministic,
            record_frames=True,
            num_envs=args.num_envs,
            seed=args.seed,
            progress=lambda done, total: bar.update(done - bar.n),
        )
    alpha = np.concatenate([r.alpha for r in records]).astype(np.float64)
    level_seeds = np.concatenate([np.full(r.length, r.level_seed) for r in records])
    stats = head_statistics(alpha, level_seeds)

    print(f"t-SNE of {min(args.tsne_points, len(alpha))} of {len(alpha)} steps ...", flush=True)
    latents = np.concatenate([r.latents for r in records])
    indices, coordinates, perplexity = tsne_embedding(latents, args.tsne_points, args.seed)
    files = {
        "decomposition_tsne.png": figure_png(
            _tsne_figure(coordinates, alpha[indices].argmax(axis=1), agent.num_heads)
        )
    }

    frames = np.concatenate([r.frames for r in records])
    rng = np.random.default_rng(args.seed)
    grids: dict[str, Any] = {}
    for head in range(agent.num_heads):
        chosen = confident_steps(alpha, head, args.grid**2, rng)
        if len(chosen) == 0:
            grids[str(head)] = None
            continue
        name = f"frames_head_{head}.png"
        min_alpha = float(alpha[chosen, head].min())
        title = f"head {head}: {len(chosen)} of {stats['steps_per_head'][head]} steps, alpha >= {min_alpha:.2f}"
        files[name] = _grid_png(frame_grid(frames[chosen], args.grid), title)
        grids[str(head)] = {"file": name, "frames": len(chosen), "min_alpha": min_alpha}

    report = {
        "checkpoint": str(agent.checkpoint),
        "levels": args.levels,
        "env_config": env_config,
        "explore": not args.deterministic,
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
    shares = ", ".join(f"head {i} {share:.1%}" for i, share in enumerate(stats["share_per_head"]))
    print(f"{stats['steps']} steps: {shares}; mean confusion {stats['mean_confusion']:.3f}")
    files["decomposition.json"] = json_bytes(report)
    write_outputs(args.out, files)
    return 0
