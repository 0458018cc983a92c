"""Navigation end to end: DVEPPO trains on MiniWorld's train split with evaluation on val,
SAVN's metrics reach RLlib's results, and the checkpoints go through ``evaluate_navigation``
and ``select_and_test`` (val, then test).

DVEPPO with the local env runner only, so that every iteration's episodes are in its
results (DVEIMPALA's remote runners deliver their samples, and episode metrics, only once
they arrive). Tiny on purpose: 32x32 frames, one kitchen scene to train on, one val scene for the
evaluation runners, a small SAVN encoder and LSTM; the scene lattices are cached on disk
(``cache_dir``) so the env runner, the evaluation runner and the in-process evaluation
build each scene once.
"""

from __future__ import annotations

import json
import warnings

import pytest

from dve_rllib.navigation.callbacks import RESULTS_KEY
from tests.integration.small import tiny_dveppo_config

pytestmark = pytest.mark.slow

TRAIN_SCENE, VAL_SCENE = "miniworld_kitchen_1", "miniworld_kitchen_21"
SMALL_NAVIGATION_MODEL = {
    "cnn_channels": (4, 8),  # 32 -> 16 -> 8: still >= the encoder's 7x7 grid
    "lstm_cell_size": 32,
    "max_seq_len": 16,
    "nav_embed_dim": 8,
    "nav_action_embed_dim": 4,
}
METRIC_NAMES = ("success", "spl", "total_reward", "episode_length")


def navigation_config(cache_dir):
    env_config = {
        "backend": "miniworld",
        "frame_width": 32,
        "frame_height": 32,
        "room_types": ["kitchen"],
        "scenes": [TRAIN_SCENE],
        "cache_dir": str(cache_dir),
        "seed": 0,
    }
    config = (
        tiny_dveppo_config(
            seed=0,
            env="navigation",
            env_config=env_config,
            model_config=SMALL_NAVIGATION_MODEL,
            dve_value_head="dve",
            dve_num_heads=2,
            dve_cc_schedule="always",
        )
        .env_runners(num_envs_per_env_runner=1, rollout_fragment_length=64)
        # 64 steps of episodes of at most 30 (the train split's limit): >= 2 end per iteration.
        .training(train_batch_size_per_learner=64, minibatch_size=32)
        .reporting(metrics_num_episodes_for_smoothing=5)
    )
    # The keys as an experiment YAML spells them (callbacks as a dotted path).
    config.update_from_dict(
        {
            "callbacks": "dve_rllib.navigation.callbacks.NavigationMetrics",
            "evaluation_interval": 1,
            "evaluation_duration": 2,
            "evaluation_duration_unit": "episodes",
            "evaluation_num_env_runners": 0,
            "evaluation_config": {"env_config": {"split": "val", "scenes": [VAL_SCENE]}},
        }
    )
    return config


def nav_keys(results: dict, *path: str) -> set[str]:
    node = results
    for key in path:
        node = node.get(key, {})
    return set(node.get(RESULTS_KEY, {}))


def test_training_with_val_evaluation_then_selection_on_val_and_test(ray_session, tmp_path):
    from dve_rllib.navigation.evaluate import evaluate_navigation
    from dve_rllib.navigation.select import SELECT_JSON, SELECT_MARKDOWN, select_and_test

    warnings.filterwarnings("ignore", message="no GloVe vector")
    trial = tmp_path / "DVEPPO_navigation_00000"
    trial.mkdir()
    (trial / "params.json").write_text("{}")
    algo = navigation_config(tmp_path / "lattices").build_algo()
    training, evaluation, checkpoints = set(), set(), []
    try:
        for iteration in range(2):
            results = algo.train()
            training |= nav_keys(results, "env_runners")
            evaluation |= nav_keys(results, "evaluation", "env_runners")
            checkpoints.append(algo.save_to_path(str(trial / f"checkpoint_{iteration:06d}")))
    finally:
        algo.stop()
    groups = ("", "kitchen/", "GreaterThan/1/")
    for keys in (training, evaluation):
        for group in groups:
            assert {f"{group}{name}" for name in METRIC_NAMES} <= keys, sorted(keys)
    assert len(checkpoints) == 2

    report, written = evaluate_navigation(
        checkpoints[-1], "val", episodes=2, num_envs=2, out=tmp_path / "val.json"
    )
    assert report["split"] == "val" and report["episodes"] == 2
    assert report["env_config"]["scenes"] == [VAL_SCENE]  # the evaluation config's val scenes
    assert {r["scene"] for r in report["per_episode"]} == {VAL_SCENE}
    for key in ("success", "spl", "total_reward", "episode_length", "kitchen/success",
                "GreaterThan/1/spl", "GreaterThan/5/episodes", "checkpoint", "label"):  # fmt: skip
        assert key in report
    assert report["label"] == "Dynamic PPO (Sparse DVE)"
    assert json.loads(written[0].read_text())["episodes"] == 2

    # The command dispatches a navigation checkpoint to the same evaluation.
    from dve_rllib.cli.main import main

    argv = ["evaluate", checkpoints[-1], "--split", "val", "--episodes", "2",
            "--out", str(tmp_path / "cli.json")]  # fmt: skip
    assert main(argv) == 0
    cli_report = json.loads((tmp_path / "cli.json").read_text())
    assert cli_report["split"] == "val" and cli_report["episodes"] == 2
    assert cli_report["per_episode"] == report["per_episode"]  # same episodes, num_envs aside

    out = tmp_path / "selection"
    selection, written = select_and_test([trial], out, episodes=2, num_envs=2)
    assert sorted(p.name for p in written) == sorted([SELECT_JSON, SELECT_MARKDOWN])
    [row] = selection["trials"]
    assert [v["checkpoint"] for v in row["val"]] == [
        str(trial / f"checkpoint_{i:06d}") for i in (0, 1)
    ]
    assert row["chosen"] in {v["checkpoint"] for v in row["val"]}
    test = row["test"]
    assert test["split"] == "test" and test["episodes"] == 2
    assert test["env_config"]["scenes"] is None  # training scenes dropped: the test split's own
    assert all(r["scene"].startswith("miniworld_kitchen_") for r in test["per_episode"])
    assert {r["scene"] for r in test["per_episode"]} <= {f"miniworld_kitchen_{i}" for i in (22, 24)}
    saved = json.loads((out / SELECT_JSON).read_text())
    assert saved["trials"][0]["chosen"] == row["chosen"]
    markdown = (out / SELECT_MARKDOWN).read_text()
    assert "| Agent | SPL (%) | Success (%) | Total Reward |" in markdown
    assert f"| Dynamic PPO (Sparse DVE) | {100 * test['spl']:.1f} |" in markdown
