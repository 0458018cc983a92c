"""The analyses' images (``dve_rllib.analysis.figures``) from synthetic data."""

from __future__ import annotations

import io

import numpy as np
import pytest

from dve_rllib.analysis import AnalysisError
from dve_rllib.analysis.figures import (
    BAR_PANEL_WIDTH,
    GIF_SCALE,
    GRID_HEADER,
    GRID_PAD,
    attention_gif,
    frame_grid,
    frame_grid_png,
)
from dve_rllib.procgen.evaluate import EpisodeRecord
from tests.analysis.synthetic import PNG_SIGNATURE


def test_frame_grid_places_frames_row_by_row_with_white_gaps():
    frames = np.stack([np.full((4, 5, 3), i * 20, np.uint8) for i in range(1, 6)])
    grid = frame_grid(frames, columns=2)
    assert grid.shape == (3 * (4 + GRID_PAD) + GRID_PAD, 2 * (5 + GRID_PAD) + GRID_PAD, 3)
    assert (grid[GRID_PAD, GRID_PAD] == 20).all()
    assert (grid[GRID_PAD, GRID_PAD + 5 + GRID_PAD] == 40).all()
    assert (grid[2 * (4 + GRID_PAD) + GRID_PAD, GRID_PAD] == 100).all()
    assert (grid[0, 0] == 255).all() and (grid[-1, -1] == 255).all()  # the missing 6th frame


def test_a_frame_grid_png_has_its_title_above_the_grid():
    from PIL import Image

    grid = frame_grid(np.zeros((4, 8, 8, 3), np.uint8), columns=2)
    data = frame_grid_png(grid, "head 0: 4 of 9 steps")
    assert data[:8] == PNG_SIGNATURE
    image = Image.open(io.BytesIO(data))
    assert image.size == (grid.shape[1], grid.shape[0] + GRID_HEADER)


def _episode(length: int, frames: bool) -> EpisodeRecord:
    rng = np.random.default_rng(length)
    alpha = rng.dirichlet(np.ones(3), size=length).astype(np.float32)
    return EpisodeRecord(
        level_seed=5,
        rewards=np.zeros(length, np.float32),
        alpha=alpha,
        mu=np.zeros((length, 3), np.float32),
        values=np.linspace(0, 1, length, dtype=np.float32),
        latents=np.zeros((length, 2), np.float32),
        features=np.zeros((length, 2), np.float32),
        frames=rng.integers(0, 256, (length, 64, 64, 3), dtype=np.uint8) if frames else None,
    )


def test_the_attention_gif_has_one_frame_per_step_with_the_alpha_panel_beside_it():
    import imageio.v3 as iio

    data = attention_gif([_episode(3, frames=True), _episode(2, frames=True)])
    assert data[:6] in (b"GIF87a", b"GIF89a")
    frames = iio.imread(data, index=None, extension=".gif")
    assert frames.shape[:3] == (5, 64 * GIF_SCALE, 64 * GIF_SCALE + BAR_PANEL_WIDTH)
    with pytest.raises(AnalysisError, match="played without recording frames"):
        attention_gif([_episode(2, frames=False)])
    with pytest.raises(AnalysisError, match="no frames to write"):
        attention_gif([])
