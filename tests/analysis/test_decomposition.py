"""``rllib analyze decompose``: head statistics, frame grids and t-SNE on synthetic data, the
scalar-critic refusal, and end to end on a real tiny checkpoint (slow)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dve_rllib.analysis import AnalysisError
from dve_rllib.analysis.decomposition import (
    CONFIDENT_POOL,
    GRID_PAD,
    confident_steps,
    frame_grid,
    head_statistics,
    require_dve_heads,
    tsne_embedding,
)
from dve_rllib.analysis.rollouts import Agent
from dve_rllib.cli.rllib import main

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def test_head_statistics_count_argmax_steps_per_head_and_level():
    alpha = np.array(
        [[0.8, 0.1, 0.1], [0.7, 0.2, 0.1], [0.1, 0.1, 0.8], [0.2, 0.6, 0.2], [1.0, 0.0, 0.0]]
    )
    stats = head_statistics(alpha, np.array([5, 5, 5, 9, 9]))
    assert stats["steps"] == 5
    assert stats["steps_per_head"] == [3, 1, 1]
    assert stats["share_per_head"] == pytest.approx([0.6, 0.2, 0.2])
    assert stats["mean_alpha_per_head"] == pytest.approx(alpha.mean(axis=0).tolist())
    expected_confusion = np.mean(1.0 / (3 * (alpha**2).sum(axis=1)))
    assert stats["mean_confusion"] == pytest.approx(expected_confusion)
    assert stats["per_level"] == {
        "5": {"steps": 3, "share_per_head": pytest.approx([2 / 3, 0.0, 1 / 3])},
        "9": {"steps": 2, "share_per_head": pytest.approx([0.5, 0.5, 0.0])},
    }


def test_confusion_is_one_over_heads_for_one_hot_and_one_for_uniform_attention():
    one_hot = np.eye(4)[[0, 1, 2, 3, 0]]
    assert head_statistics(one_hot, np.zeros(5))["mean_confusion"] == pytest.approx(0.25)
    uniform = np.full((5, 4), 0.25)
    assert head_statistics(uniform, np.zeros(5))["mean_confusion"] == pytest.approx(1.0)


def test_confident_steps_come_from_the_heads_most_confident_steps():
    rng = np.random.default_rng(0)
    alpha = rng.dirichlet(np.ones(3), size=500)
    count = 10
    chosen = confident_steps(alpha, 1, count, np.random.default_rng(1))
    assert len(chosen) == count == len(set(chosen.tolist()))
    mine = np.flatnonzero(alpha.argmax(axis=1) == 1)
    assert set(chosen.tolist()) <= set(mine.tolist())
    threshold = np.sort(alpha[mine, 1])[::-1][CONFIDENT_POOL * count - 1]
    assert (alpha[chosen, 1] >= threshold).all()
    assert (np.diff(alpha[chosen, 1]) <= 0).all()  # most confident first
    unused = np.tile([0.5, 0.3, 0.2], (20, 1))
    assert len(confident_steps(unused, 2, count, rng)) == 0
    assert len(confident_steps(unused, 0, count, rng)) == count  # all 20 qualify, 10 drawn


def test_frame_grid_places_frames_row_by_row_with_white_gaps():
    frames = np.stack([np.full((4, 5, 3), i * 20, np.uint8) for i in range(1, 6)])
    grid = frame_grid(frames, columns=2)
    assert grid.shape == (3 * (4 + GRID_PAD) + GRID_PAD, 2 * (5 + GRID_PAD) + GRID_PAD, 3)
    assert (grid[GRID_PAD, GRID_PAD] == 20).all()
    assert (grid[GRID_PAD, GRID_PAD + 5 + GRID_PAD] == 40).all()
    assert (grid[2 * (4 + GRID_PAD) + GRID_PAD, GRID_PAD] == 100).all()
    assert (grid[0, 0] == 255).all() and (grid[-1, -1] == 255).all()  # the missing 6th frame


def test_tsne_subsamples_and_refuses_too_few_steps():
    latents = np.random.default_rng(0).normal(size=(120, 6))
    indices, coordinates, perplexity = tsne_embedding(latents, 50, seed=0)
    assert coordinates.shape == (50, 2) and len(set(indices.tolist())) == 50
    assert perplexity == pytest.approx(49 / 3)
    with pytest.raises(AnalysisError, match=r"too few steps for a t-SNE: 3 \(need 4\)"):
        tsne_embedding(latents[:3], 50, seed=0)


def test_a_scalar_critic_has_no_decomposition():
    import gymnasium as gym

    from dve_rllib.models.rl_module import ActorCriticRLModule

    module = ActorCriticRLModule(
        observation_space=gym.spaces.Box(0, 255, (64, 64, 3), np.uint8),
        action_space=gym.spaces.Discrete(15),
        model_config={"cnn_channels": (4, 8, 8), "cnn_out_dim": 32, "lstm_cell_size": 16},
    )
    agent = Agent(module=module, config={}, checkpoint=Path("/runs/ppo/checkpoint_000003"))
    with pytest.raises(
        AnalysisError,
        match=r"/runs/ppo/checkpoint_000003: the critic has 1 value head \(a scalar critic\), so there "
        r"is no decomposition; give a DVE / Sparse DVE checkpoint \(num_heads >= 2\)",
    ):
        require_dve_heads(agent)


def test_decompose_refuses_bad_arguments_before_loading_anything(tmp_path, capsys):
    a_file = tmp_path / "taken.png"
    a_file.write_bytes(b"")
    cases = [
        (["--out", str(a_file)], f"--out {a_file}: is an existing file; give a directory"),
        (["--grid", "0", "--out", str(tmp_path / "o")], "--grid must be >= 1, got 0"),
        (["--out", str(tmp_path / "o")], f"{tmp_path / 'missing'}: no such checkpoint"),
    ]
    for argv, message in cases:
        assert main(["analyze", "decompose", str(tmp_path / "missing"), *argv]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_decompose_a_sparse_dve_agent_end_to_end(tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "decomposition"
    argv = ["analyze", "decompose", tiny_checkpoint, "--episodes", "3", "--num-envs", "3",
            "--tsne-points", "300", "--grid", "4", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    report = json.loads((out / "decomposition.json").read_text())
    assert report["num_heads"] == 3 and report["episodes"] == 3 and report["levels"] == "train"
    assert sum(report["share_per_head"]) == pytest.approx(1.0)
    assert sum(report["steps_per_head"]) == report["steps"]
    assert len(report["mean_alpha_per_head"]) == 3
    assert sum(report["mean_alpha_per_head"]) == pytest.approx(1.0, abs=1e-5)
    assert 1 / 3 - 1e-6 <= report["mean_confusion"] <= 1 + 1e-6
    assert sum(level["steps"] for level in report["per_level"].values()) == report["steps"]
    assert all(0 <= int(seed) < 20 for seed in report["per_level"])  # the 20 training levels
    for level in report["per_level"].values():
        assert sum(level["share_per_head"]) == pytest.approx(1.0)
    assert report["tsne"]["points"] == min(300, report["steps"])
    for head, steps in enumerate(report["steps_per_head"]):
        grid = report["frame_grids"][str(head)]
        if steps == 0:
            assert grid is None
            continue
        assert grid["frames"] == min(16, steps)
        data = (out / grid["file"]).read_bytes()
        assert data[:8] == PNG_SIGNATURE and len(data) > 2000
    tsne = (out / "decomposition_tsne.png").read_bytes()
    assert tsne[:8] == PNG_SIGNATURE and len(tsne) > 2000
    assert "mean confusion" in capsys.readouterr().out
