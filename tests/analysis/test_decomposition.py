"""The state-space decomposition (``dve_rllib.analysis.decomposition``): head statistics and
t-SNE on synthetic data, the scalar-critic refusal, the refusals before loading anything.
End to end on a real checkpoint: tests/cli/test_cli_analyze.py."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from dve_rllib.analysis import AnalysisError
from dve_rllib.analysis.decomposition import (
    CONFIDENT_POOL,
    confident_steps,
    decompose,
    head_statistics,
    require_dve_heads,
    tsne_embedding,
)
from dve_rllib.checkpoint.loading import CheckpointError
from dve_rllib.rollouts import Agent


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


def test_tsne_subsamples_and_refuses_too_few_steps():
    latents = np.random.default_rng(0).normal(size=(120, 6))
    indices, coordinates, perplexity = tsne_embedding(latents, 50, seed=0)
    assert coordinates.shape == (50, 2) and len(set(indices.tolist())) == 50
    assert perplexity == pytest.approx(49 / 3)
    with pytest.raises(AnalysisError, match=r"too few steps for a t-SNE: 3 \(need 4\)"):
        tsne_embedding(latents[:3], 50, seed=0)


def test_a_scalar_critic_has_no_decomposition():
    import gymnasium as gym

    from dve_rllib.procgen.module import ProcGenRLModule

    module = ProcGenRLModule(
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


def test_decompose_refuses_bad_arguments_before_loading_anything(tmp_path):
    a_file = tmp_path / "taken.png"
    a_file.write_bytes(b"")
    out = tmp_path / "o"
    cases = [
        ({"out": a_file}, f"{a_file}: output path is an existing file; give a directory"),
        ({"grid": 0}, "grid must be >= 1, got 0"),
        ({"tsne_points": 0}, "tsne_points must be >= 1, got 0"),
        ({}, f"{tmp_path / 'missing'}: no such checkpoint"),
    ]
    for arguments, message in cases:
        with pytest.raises((AnalysisError, CheckpointError), match=re.escape(message)):
            decompose(tmp_path / "missing", **{"out": out, **arguments})
    assert not out.exists()
