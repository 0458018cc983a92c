"""``rllib analyze true-values | clusters | aic | decompose``: argument errors and outputs in-process,
one end-to-end run in a subprocess, and the chain on a real tiny checkpoint (slow)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from dve_rllib.analysis.true_values import load_true_values
from dve_rllib.cli.main import main
from tests.analysis.synthetic import PNG_SIGNATURE, assert_png, synthetic_true_values


def test_aic_prints_the_choice_of_n_b_and_writes_its_files(tmp_path, capsys):
    path = synthetic_true_values(tmp_path / "tv.npz", levels=60, states=20)
    out = tmp_path / "aic"
    assert main(["analyze", "aic", str(path), "--max-components", "6", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "N_b = argmin AIC = 3 (C = 1..6, 60 levels)" in stdout
    for name in ("aic.png", "aic.json"):
        assert f"written: {out / name}" in stdout
    assert json.loads((out / "aic.json").read_text())["num_heads"] == 3


def test_clusters_takes_repeated_states_and_writes_its_files(tmp_path, capsys):
    path = synthetic_true_values(tmp_path / "tv.npz", levels=12)
    out = tmp_path / "clusters"
    argv = ["analyze", "clusters", str(path), "--state", "3", "--state", "17",
            "--neighbours", "20", "--max-components", "4", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    assert f"written: {out / 'clusters.json'}" in capsys.readouterr().out
    report = json.loads((out / "clusters.json").read_text())
    assert [s["state"] for s in report["states"]] == [3, 17]
    assert report["neighbours"] == 20 and report["max_components"] == 4
    assert_png(out / "clusters.png")


@pytest.mark.parametrize(
    "argv, message",
    [
        (
            ["clusters", "TV", "--neighbours", "0"],
            "argument --neighbours: must be an integer >= 1, got '0'",
        ),
        (
            ["clusters", "TV", "--state", "-1"],
            "argument --state: must be an integer >= 0, got '-1'",
        ),
        (["clusters", "TV", "--state", "1", "--states", "2"], "not allowed with argument --state"),
        (["aic", "TV", "--covariance", "full"], "argument --covariance: invalid choice: 'full'"),
        (["aic", "TV", "--n-init", "x"], "argument --n-init: must be an integer, got 'x'"),
        (
            ["true-values", "CKPT", "--states", "0"],
            "argument --states: must be an integer >= 1, got '0'",
        ),
        (["true-values", "CKPT", "--lr", "0"], "argument --lr: must be a number > 0, got '0'"),
        (["decompose", "CKPT", "--grid", "0"], "argument --grid: must be an integer >= 1, got '0'"),
        (["decompose", "CKPT", "--levels", "all"], "argument --levels: invalid choice: 'all'"),
        (
            ["decompose", "CKPT", "--seed", "-3"],
            "argument --seed: must be an integer >= 0, got '-3'",
        ),
    ],
)
def test_bad_options_are_usage_errors(tmp_path, capsys, argv, message):
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as exit_info:
        main(["analyze", *argv, "--out", str(out)])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("analysis", ["true-values", "clusters", "aic", "decompose"])
def test_every_analysis_needs_an_output_directory(capsys, analysis):
    with pytest.raises(SystemExit) as exit_info:
        main(["analyze", analysis, "INPUT"])
    assert exit_info.value.code == 2
    assert "the following arguments are required: --out" in capsys.readouterr().err


def test_bad_paths_exit_2_with_the_path_and_the_problem(tmp_path, capsys):
    path = synthetic_true_values(tmp_path / "tv.npz")
    a_file = tmp_path / "taken"
    a_file.write_text("")
    cases = [
        (
            ["aic", str(path), "--out", str(a_file)],
            f"{a_file}: output path is an existing file; give a directory",
        ),
        (["aic", str(path), "--out", str(a_file / "sub")], f"is inside {a_file}, an existing file"),
        (
            ["aic", str(tmp_path / "no.npz"), "--out", str(tmp_path / "o")],
            f"{tmp_path / 'no.npz'}: no such file",
        ),
        (
            ["aic", str(path), "--max-components", "13", "--out", str(tmp_path / "o")],
            "max_components 13: too few levels: " + str(path) + " has 12 levels",
        ),
        (
            ["clusters", str(a_file), "--out", str(tmp_path / "o")],
            f"{a_file}: not a true-values file",
        ),
        (
            ["clusters", str(path), "--state", "30", "--out", str(tmp_path / "o")],
            f"state 30: {path} has 30 states (0..29)",
        ),
        (
            ["true-values", str(tmp_path / "nockpt"), "--out", str(tmp_path / "o")],
            f"{tmp_path / 'nockpt'}: no such checkpoint",
        ),
        (
            ["decompose", str(tmp_path / "missing"), "--out", str(a_file)],
            f"{a_file}: output path is an existing file; give a directory",
        ),
        (
            ["decompose", str(tmp_path / "missing"), "--out", str(tmp_path / "o")],
            f"{tmp_path / 'missing'}: no such checkpoint",
        ),
    ]
    for argv, message in cases:
        assert main(["analyze", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("rllib: error: ") and err.count("\n") == 1, err
        assert message in err, argv
    assert not (tmp_path / "o").exists()


def test_the_console_script_runs_an_analysis_end_to_end(tmp_path):
    """The one subprocess test of the analyze commands: `python -m dve_rllib.cli.main`."""
    path = synthetic_true_values(tmp_path / "tv.npz", levels=60, states=20)
    out = tmp_path / "aic"
    command = [sys.executable, "-m", "dve_rllib.cli.main", "analyze", "aic", str(path),
               "--max-components", "6", "--out", str(out)]  # fmt: skip
    completed = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stderr
    assert "N_b = argmin AIC = 3" in completed.stdout
    assert sorted(p.name for p in out.iterdir()) == ["aic.json", "aic.png"]
    completed = subprocess.run(
        [*command[:-1], str(path)], capture_output=True, text=True, timeout=120
    )  # --out is the input file
    assert completed.returncode == 2
    assert completed.stderr == (
        f"rllib: error: {path}: output path is an existing file; give a directory\n"
    )


@pytest.mark.slow
def test_true_values_then_clusters_then_aic_on_a_real_checkpoint(tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "true_values"
    argv = ["analyze", "true-values", tiny_checkpoint, "--levels", "6", "--states", "24",
            "--episodes-per-level", "2", "--steps", "30", "--num-envs", "2", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    data = load_true_values(out / "true_values.npz")
    assert data.true_values.shape == (6, 24)
    seeds = data["level_seeds"].tolist()
    assert len(set(seeds)) == 6 and all(
        0 <= s < 20 for s in seeds
    )  # the agent's 20 training levels
    state_levels = data["pool_level_seeds"][data["state_ids"]]
    assert set(state_levels.tolist()) == set(seeds)  # states drawn across all levels
    np.testing.assert_array_equal(
        data["critic_values"], data["pool_critic_values"][data["state_ids"]]
    )
    np.testing.assert_array_equal(data["features"], data["pool_features"][data["state_ids"]])
    assert data["state_frames"].shape == (24, 64, 64, 3) and data["state_frames"].dtype == np.uint8
    assert data["features"].shape[1] == 32  # the tiny module's CNN features
    summary = json.loads((out / "true_values.json").read_text())
    assert summary["shape"] == [6, 24] and summary["level_seeds"] == seeds
    assert summary["gamma"] == pytest.approx(0.99)  # RLlib's PPO default, not set by the fixture
    assert summary["num_heads"] == 3
    assert [level["level_seed"] for level in summary["per_level"]] == seeds
    assert sum(level["states_sampled"] for level in summary["per_level"]) == 24
    assert sum(level["steps"] for level in summary["per_level"]) == summary["pool_steps"]
    for level in summary["per_level"]:
        assert level["episodes"] == 2
        assert level["fine_tune_mse_after"] < level["fine_tune_mse_before"]
    assert_png(out / "true_values.png")

    clusters = tmp_path / "clusters"
    argv = ["analyze", "clusters", str(out / "true_values.npz"), "--states", "2",
            "--neighbours", "20", "--max-components", "3", "--out", str(clusters)]  # fmt: skip
    assert main(argv) == 0
    report = json.loads((clusters / "clusters.json").read_text())
    assert len(report["states"]) == 2
    for state in report["states"]:
        assert len(state["true_values"]["samples"]) == 6
        assert len(state["similar_states"]["critic_values"]) == 20
        assert 1 <= state["true_values"]["best_components"] <= 3
        assert sum(state["true_values"]["gmm_weights"]) == pytest.approx(1.0)
    assert_png(clusters / "clusters.png")

    aic = tmp_path / "aic"
    assert (
        main(
            [
                "analyze",
                "aic",
                str(out / "true_values.npz"),
                "--max-components",
                "6",
                "--out",
                str(aic),
            ]
        )
        == 0
    )
    report = json.loads((aic / "aic.json").read_text())
    assert report["components"] == [1, 2, 3, 4, 5, 6]
    fitted = [a for a in report["aic"] if a is not None]
    assert report["num_heads"] == report["components"][report["aic"].index(min(fitted))]
    # 6 levels cannot give C >= 3 components of >= 3 levels each.
    assert {3, 4, 5, 6} <= set(report["degenerate_components"])
    assert_png(aic / "aic.png")
    assert "N_b = argmin AIC" in capsys.readouterr().out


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
