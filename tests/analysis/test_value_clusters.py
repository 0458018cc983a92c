"""Fig. 1 and the AIC choice of N_b (``dve_rllib.analysis.value_clusters``) on synthetic
true-values files: what they compute and write, and what they refuse."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from dve_rllib.analysis import AnalysisError
from dve_rllib.analysis.true_values import load_true_values
from dve_rllib.analysis.value_clusters import aic_choice, similar_states, value_clusters
from tests.analysis.synthetic import assert_png, synthetic_true_values


def test_similar_states_are_the_nearest_from_other_episodes_beyond_the_duplicate_threshold():
    features = np.array([[0.0], [0.1], [0.0], [0.5], [2.0], [0.2], [3.0]])
    episodes = np.array([0, 0, 1, 1, 1, 2, 2])
    nearest, distances = similar_states(features, features[0], count=3, exclude=episodes == 0)
    assert nearest.tolist() == [5, 3, 4]  # index 2 is an exact copy (distance 0): a duplicate
    np.testing.assert_allclose(distances, [0.2, 0.5, 2.0])
    nearest, _ = similar_states(
        features, features[0], count=2, exclude=episodes == 0, min_distance=0.3
    )
    assert nearest.tolist() == [3, 4]
    with pytest.raises(
        AnalysisError, match=r"neighbours 5: too few states: only 4 pool steps qualify"
    ):
        similar_states(features, features[0], count=5, exclude=episodes == 0)


def test_aic_writes_the_curve_and_chooses_three_heads(tmp_path):
    path = synthetic_true_values(tmp_path / "tv.npz", levels=60, states=20)
    out = tmp_path / "aic"
    seen = []
    report, written = aic_choice(path, out, max_components=6, progress=seen.append)
    assert written == [out / "aic.png", out / "aic.json"]
    assert json.loads((out / "aic.json").read_text()) == json.loads(
        json.dumps(report, default=list)
    )
    assert seen == [1, 2, 3, 4, 5, 6]
    assert report["num_heads"] == 3
    assert report["components"] == [1, 2, 3, 4, 5, 6]
    assert len(report["aic"]) == len(report["aic_per_level"]) == len(report["bic"]) == 6
    assert report["aic_per_level"][2] == min(a for a in report["aic_per_level"] if a is not None)
    assert report["aic_per_level"][0] == pytest.approx(report["aic"][0] / 60)
    assert (report["levels"], report["states"], report["states_fit"]) == (60, 20, 20)
    assert sum(report["best_weights"]) == pytest.approx(1.0)
    assert_png(out / "aic.png")


def test_clusters_write_one_row_per_state(tmp_path):
    path = synthetic_true_values(tmp_path / "tv.npz", levels=12)
    out = tmp_path / "clusters"
    _, written = value_clusters(path, out, state=[3, 17], neighbours=20, max_components=4)
    assert written == [out / "clusters.png", out / "clusters.json"]
    report = json.loads((out / "clusters.json").read_text())
    assert [s["state"] for s in report["states"]] == [3, 17]
    data = load_true_values(path)
    for state in report["states"]:
        true = state["true_values"]
        assert true["samples"] == pytest.approx(data.true_values[:, state["state"]].tolist())
        assert len(true["gmm_means"]) == len(true["gmm_weights"]) == true["best_components"]
        assert sum(true["gmm_weights"]) == pytest.approx(1.0)
        assert set(true["aic_per_components"]) == {"1", "2", "3", "4"}
        similar = state["similar_states"]
        assert len(similar["pool_ids"]) == len(similar["critic_values"]) == 20
        own_episode = data["pool_episode_ids"][data["state_ids"][state["state"]]]
        assert own_episode not in data["pool_episode_ids"][similar["pool_ids"]]
        assert similar["critic_values"] == pytest.approx(
            data["pool_critic_values"][similar["pool_ids"]].tolist()
        )
    assert_png(out / "clusters.png")


@pytest.mark.parametrize(
    "arguments, message",
    [
        ({"state": [30]}, r"state 30: .*tv.npz has 30 states \(0..29\)"),
        ({"states": 31}, r"states 31: too few states: .*tv.npz has 30"),
        ({"max_components": 13}, r"max_components 13: too few levels: .* has 12 levels"),
        (
            {"neighbours": 3, "max_components": 4},
            r"neighbours 3 must be >= max_components 4",
        ),
        ({"neighbours": 295}, r"neighbours 295: too few states: only 290 pool steps qualify"),
        ({"neighbours": 0}, r"neighbours must be >= 1, got 0"),
        ({"states": 0}, r"states must be >= 1, got 0"),
    ],
)
def test_clusters_refuse_requests_the_file_cannot_serve(tmp_path, arguments, message):
    path = synthetic_true_values(tmp_path / "tv.npz")
    out = tmp_path / "out"
    with pytest.raises(AnalysisError, match=message):
        value_clusters(path, out, **arguments)
    assert not out.exists()


def test_bad_paths_and_arguments_are_refused_with_the_path_or_argument(tmp_path):
    path = synthetic_true_values(tmp_path / "tv.npz")
    a_file = tmp_path / "taken"
    a_file.write_text("")
    out = tmp_path / "o"
    cases = [
        (
            aic_choice,
            path,
            a_file,
            {},
            f"{a_file}: output path is an existing file; give a directory",
        ),
        (aic_choice, path, a_file / "sub", {}, f"is inside {a_file}, an existing file"),
        (aic_choice, tmp_path / "no.npz", out, {}, f"{tmp_path / 'no.npz'}: no such file"),
        (
            aic_choice,
            path,
            out,
            {"max_components": 13},
            f"max_components 13: too few levels: {path} has 12 levels",
        ),
        (aic_choice, path, out, {"covariance": "full"}, "covariance 'full'; allowed:"),
        (aic_choice, path, out, {"n_init": 0}, "n_init must be >= 1, got 0"),
        (value_clusters, a_file, out, {}, f"{a_file}: not a true-values file"),
    ]
    for function, source, target, arguments, message in cases:
        with pytest.raises(AnalysisError, match=re.escape(message)):
            function(source, target, **arguments)
    assert not out.exists()
