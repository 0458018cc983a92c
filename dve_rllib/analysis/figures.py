"""The analyses' figures and images: matplotlib figures, frame grids, the attention GIF.

Each function draws from plain arrays, DataFrames or the analyses' result
objects and returns a matplotlib ``Figure`` (object-oriented API, no pyplot:
no global state, no display needed; ``outputs.figure_png`` renders it) or
image bytes. Nothing here computes an analysis.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from dve_rllib.analysis.errors import AnalysisError
from dve_rllib.analysis.mixtures import MIN_COMPONENT_SAMPLES
from dve_rllib.variants import VARIANT_SLUGS

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.figure import Figure

    from dve_rllib.analysis.mixtures import MixtureSelection
    from dve_rllib.analysis.true_values import TrueValues
    from dve_rllib.procgen.evaluate import EpisodeRecord

#: Frames of a frame grid are GRID_PAD pixels apart, under a GRID_HEADER-pixel title.
GRID_PAD = 2
GRID_HEADER = 18
#: The attention GIF shows the 64x64 frames at 256x256, beside a panel of this width.
GIF_SCALE = 4
BAR_PANEL_WIDTH = 160
#: The colour of each variant in the learning curves.
VARIANT_COLORS = dict(zip(VARIANT_SLUGS, ("tab:blue", "tab:orange", "tab:green"), strict=True))


# --------------------------------------------------------------------------- true values


def true_values_heatmap(arrays: dict[str, np.ndarray]) -> Figure:
    """V(s_j, M_i) as an image, with the trained critic's V_hat(s_j) on the same scale below."""
    from matplotlib.figure import Figure

    values, seeds = arrays["true_values"], arrays["level_seeds"]
    critic = arrays["critic_values"]
    order = np.lexsort((critic, arrays["pool_level_seeds"][arrays["state_ids"]]))
    low, high = float(min(values.min(), critic.min())), float(max(values.max(), critic.max()))
    figure = Figure(figsize=(10, 2.5 + 0.12 * len(seeds)), layout="constrained")
    grid = figure.add_gridspec(2, 1, height_ratios=(max(4, len(seeds) // 2), 1))
    axes = figure.add_subplot(grid[0])
    image = axes.imshow(
        values[:, order],
        aspect="auto",
        interpolation="nearest",
        cmap="viridis",
        vmin=low,
        vmax=high,
    )
    axes.set_ylabel("fine-tuned head of level M_i")
    if len(seeds) <= 30:
        axes.set_yticks(range(len(seeds)), [str(s) for s in seeds], fontsize=7)
    axes.set_xticks([])
    axes.set_title(f"True per-level values: {values.shape[0]} levels x {values.shape[1]} states")
    critic_axes = figure.add_subplot(grid[1], sharex=axes)
    critic_axes.imshow(
        critic[order][None, :],
        aspect="auto",
        interpolation="nearest",
        cmap="viridis",
        vmin=low,
        vmax=high,
    )
    critic_axes.set_yticks([0], ["critic V_hat"], fontsize=8)
    critic_axes.set_xlabel("state s_j (grouped by the level it was played in, then by V_hat)")
    figure.colorbar(image, ax=[axes, critic_axes], label="value")
    return figure


# --------------------------------------------------------------------------- value clusters


def clusters_figure(
    data: TrueValues, results: list[dict[str, Any]], true_fits: list[MixtureSelection]
) -> Figure:
    from matplotlib.figure import Figure

    figure = Figure(figsize=(12, 3 * len(results)), layout="constrained")
    grid = figure.add_gridspec(len(results), 3, width_ratios=(1, 2.2, 2.2))
    for row, (result, selection) in enumerate(zip(results, true_fits, strict=True)):
        true = result["true_values"]["samples"]
        critic = result["similar_states"]["critic_values"]
        frame_axes = figure.add_subplot(grid[row, 0])
        frame_axes.imshow(data["state_frames"][result["state"]])
        frame_axes.set_axis_off()
        frame_axes.set_title(f"state {result['state']} (level {result['level_seed']})", fontsize=9)

        true_axes = figure.add_subplot(grid[row, 1])
        true_axes.hist(true, bins="auto", density=True, color="tab:blue", alpha=0.6)
        xs = np.linspace(true.min() - 0.1 * np.ptp(true), true.max() + 0.1 * np.ptp(true), 400)
        best = selection.best
        true_axes.plot(
            xs, best.density(xs), color="black", label=f"GMM, C = {best.components} (AIC)"
        )
        true_axes.set_title(f"true values V(s_j, M_i) over {data.num_levels} levels", fontsize=9)
        true_axes.legend(fontsize=8)

        critic_axes = figure.add_subplot(grid[row, 2], sharex=true_axes)
        critic_axes.hist(critic, bins="auto", density=True, color="tab:orange", alpha=0.6)
        critic_axes.axvline(
            result["critic_value"], color="black", linestyle="--", label="V_hat(s_j)"
        )
        critic_axes.set_title(f"critic V_hat over {len(critic)} similar states", fontsize=9)
        critic_axes.legend(fontsize=8)
        if row == len(results) - 1:
            true_axes.set_xlabel("value")
            critic_axes.set_xlabel("value")
    return figure


def aic_figure(selection: MixtureSelection) -> Figure:
    from matplotlib.figure import Figure

    fitted = [fit for fit in selection.fits if fit is not None]
    components = [fit.components for fit in fitted]
    curve = [fit.aic / selection.num_samples for fit in fitted]
    best = selection.best
    figure = Figure(figsize=(6, 4), layout="constrained")
    axes = figure.add_subplot()
    axes.plot(components, curve, marker="o")
    axes.plot(
        [best.components],
        [best.aic / selection.num_samples],
        marker="*",
        markersize=16,
        color="tab:red",
        linestyle="none",
        label=f"minimum: N_b = {best.components}",
    )
    axes.set_xticks(components)
    axes.set_xlabel("GMM components C")
    axes.set_ylabel("AIC / N")
    axes.set_title(f"AIC / N over C, N = {selection.num_samples} levels")
    if selection.degenerate:
        axes.text(
            0.02,
            0.02,
            f"no fit for C in {selection.degenerate}: a component of < {MIN_COMPONENT_SAMPLES} levels",
            transform=axes.transAxes,
            fontsize=8,
        )
    axes.legend()
    return figure


# --------------------------------------------------------------------------- decomposition


def tsne_figure(coordinates: np.ndarray, heads: np.ndarray, num_heads: int) -> Figure:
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


def frame_grid_png(grid: np.ndarray, title: str) -> bytes:
    """PNG bytes of a frame grid with a one-line title above it."""
    from PIL import Image, ImageDraw

    image = Image.new("RGB", (grid.shape[1], grid.shape[0] + GRID_HEADER), (255, 255, 255))
    image.paste(Image.fromarray(grid), (0, GRID_HEADER))
    ImageDraw.Draw(image).text((GRID_PAD, 3), title, fill=(0, 0, 0))
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return buffer.getvalue()


# --------------------------------------------------------------------------- evaluation


def attention_gif(records: Sequence[EpisodeRecord]) -> bytes:
    """GIF bytes: each frame enlarged, with a bar per head (alpha_i) and V beside it."""
    import imageio.v3 as iio

    frames = []
    for record in records:
        if record.frames is None:
            raise AnalysisError("episodes were played without recording frames")
        for t in range(record.length):
            frames.append(
                _compose(
                    record.frames[t], record.alpha[t], float(record.values[t]), record.level_seed
                )
            )
    if not frames:
        raise AnalysisError("no frames to write")
    return iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=50, loop=0)


def _compose(frame: np.ndarray, alpha: np.ndarray, value: float, level_seed: int) -> np.ndarray:
    from PIL import Image, ImageDraw

    big = np.kron(frame, np.ones((GIF_SCALE, GIF_SCALE, 1), dtype=np.uint8))
    height = big.shape[0]
    panel = Image.new("RGB", (BAR_PANEL_WIDTH, height), (255, 255, 255))
    draw = ImageDraw.Draw(panel)
    num_heads = len(alpha)
    top, bottom = 22, height - 34
    slot = (BAR_PANEL_WIDTH - 20) / num_heads
    for i, weight in enumerate(alpha):
        x0 = 10 + i * slot + slot * 0.15
        x1 = 10 + (i + 1) * slot - slot * 0.15
        y0 = bottom - float(weight) * (bottom - top)
        draw.rectangle([x0, top, x1, bottom], outline=(200, 200, 200))
        draw.rectangle([x0, y0, x1, bottom], fill=(40, 90, 200))
        draw.text((x0, bottom + 4), f"a{i}", fill=(0, 0, 0))
    draw.text((10, 4), f"V={value:.2f}", fill=(0, 0, 0))
    draw.text((10, height - 14), f"level {level_seed}", fill=(0, 0, 0))
    return np.concatenate([big, np.asarray(panel)], axis=1)


# --------------------------------------------------------------------------- results


def learning_curves_figure(
    title: str, curves: Sequence[tuple[str, str, pd.DataFrame, int]]
) -> Figure:
    """Reward and episode length against env steps, one line per variant, band = min..max.

    ``curves``: (variant slug, label, curve, runs) per variant, the curve as
    ``results.learning_curve`` returns it. 11 x 4 inches.
    """
    from matplotlib.figure import Figure

    figure = Figure(figsize=(11, 4), layout="constrained")
    axes = figure.subplots(1, 2)
    for slug, label, curve, runs in curves:
        color = VARIANT_COLORS[slug]
        for ax, metric in zip(axes, ("total_reward", "episode_length"), strict=True):
            x = curve["env_steps"]
            ax.plot(
                x,
                curve[f"{metric}_mean"],
                color=color,
                marker="." if len(x) <= 100 else None,  # sparse evaluation reports
                label=f"{label} (n={runs})",
            )
            ax.fill_between(
                x, curve[f"{metric}_min"], curve[f"{metric}_max"], color=color, alpha=0.2
            )
    for ax, ylabel in zip(axes, ("total reward", "episode length"), strict=True):
        ax.set_xlabel("env steps")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best")
    figure.suptitle(title)
    return figure
