"""The navigation evaluation without Ray or MiniWorld: the report's aggregates, the env config,
the player's bookkeeping (fake envs and module), the selection rule and the Markdown table.
Training, a real checkpoint and MiniWorld: tests/integration/test_navigation_training.py."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from dve_rllib.analysis import AnalysisError
from dve_rllib.checkpoint.loading import CheckpointInfo
from dve_rllib.navigation.evaluate import (
    DEFAULT_EPISODES_PER_ROOM_TYPE,
    agent_label,
    is_navigation_checkpoint,
    navigation_env_config,
    navigation_report,
    play_navigation_episodes,
)
from dve_rllib.navigation.metrics import episode_metrics
from dve_rllib.navigation.select import best_checkpoint, find_checkpointed_trials
from dve_rllib.navigation.tables import agent_rows, paper_method, pooled_name, selection_markdown


def record(success, L, P, room, reward=None):
    reward = (5.0 - 0.01 * (P - 1)) if success else -0.01 * P if reward is None else reward
    return episode_metrics(
        success=success, shortest_path_length=L, path_length=P, total_reward=reward, room_type=room
    )


def test_the_report_aggregates_overall_per_room_type_and_in_savns_buckets():
    records = [
        record(True, 4, 8, "kitchen"),  # spl 0.5, bucket 1 only
        record(False, 6, 100, "kitchen"),  # bucket 1 and 5
        record(True, 5, 5, "bedroom"),  # spl 1, bucket 1 and 5
        record(False, None, 100, "bedroom"),  # unreachable: in every bucket
    ]
    report = navigation_report(records, checkpoint=Path("/x/checkpoint_000001"), split="val")
    assert report["checkpoint"] == "/x/checkpoint_000001" and report["split"] == "val"
    assert report["episodes"] == 4 and isinstance(report["episodes"], int)
    assert report["success"] == 0.5
    assert report["spl"] == pytest.approx((0.5 + 1.0) / 4)
    assert report["episode_length"] == pytest.approx((8 + 100 + 5 + 100) / 4)
    assert report["kitchen/episodes"] == 2 and report["kitchen/spl"] == pytest.approx(0.25)
    assert report["bedroom/success"] == 0.5
    assert report["GreaterThan/1/episodes"] == 4
    assert report["GreaterThan/5/episodes"] == 3
    assert report["GreaterThan/5/success"] == pytest.approx(1 / 3)
    assert report["GreaterThan/5/spl"] == pytest.approx(1 / 3)
    assert report["total_reward"] == pytest.approx(sum(r["total_reward"] for r in records) / 4)
    assert len(report["per_episode"]) == 4


def test_the_env_config_takes_the_evaluation_config_of_the_same_split_only():
    config = {
        "env_config": {"scenes": ["a"], "seed": 7, "frame_width": 32, "vector_index": 3},
        "evaluation_config": {"env_config": {"split": "val", "scenes": ["v"]}},
    }
    val = navigation_env_config(config, "val", seed=1)
    assert val == {"scenes": ["v"], "seed": 1, "frame_width": 32, "split": "val"}
    test = navigation_env_config(config, "test", overrides={"frame_width": 16})
    assert test == {"scenes": ["a"], "seed": 0, "frame_width": 16, "split": "test"}
    with pytest.raises(AnalysisError, match="split 'train': allowed are val, test"):
        navigation_env_config(config, "train")


def info(env="navigation", algorithm="DVEIMPALA", **config):
    return CheckpointInfo(Path("/c"), algorithm, {"env": env, **config})


def test_labels_follow_the_variant_and_the_base_algorithm():
    assert agent_label(info(dve_value_head="scalar", dve_cc_schedule="off")) == "A3C"
    assert agent_label(info(dve_value_head="dve", dve_cc_schedule="off")) == "Dynamic A3C (DVE)"
    sparse = info(dve_value_head="dve", dve_cc_schedule="plateau")
    assert agent_label(sparse) == "Dynamic A3C (Sparse DVE)"
    ppo = info(algorithm="DVEPPO", dve_value_head="scalar", dve_cc_schedule="off")
    assert agent_label(ppo) == "PPO"
    assert agent_label(info(algorithm="SAVN", dve_value_head="scalar")) == "SAVN"
    savn_dve = info(algorithm="SAVN", dve_value_head="dve", dve_cc_schedule="plateau")
    assert agent_label(savn_dve) == "Dynamic SAVN (Sparse DVE)"


def test_the_papers_method_is_the_algorithm_and_the_critic():
    assert paper_method("DVEIMPALA", {"dve_value_head": "scalar"}) == "A3C"
    assert paper_method("DVEIMPALA", {"dve_value_head": "dve"}) == "Dynamic A3C"
    assert paper_method("SAVN", {"dve_value_head": "scalar"}) == "SAVN"
    assert paper_method("SAVN", {"dve_value_head": "dve"}) == "Dynamic SAVN"
    assert paper_method("DVEPPO", {"dve_value_head": "dve"}) is None
    assert paper_method("SAVN", {}) is None


def test_navigation_checkpoints_are_told_by_their_env():
    from dve_rllib.navigation.env import NavigationEnv

    assert is_navigation_checkpoint(info("navigation"))
    assert is_navigation_checkpoint(info(NavigationEnv))
    assert is_navigation_checkpoint(info("dve_rllib.navigation.env.NavigationEnv"))
    assert not is_navigation_checkpoint(info("procgen"))
    assert not is_navigation_checkpoint(info(None))


def test_the_best_checkpoint_is_by_success_then_spl_then_the_earliest():
    reports = [
        {"success": 0.3, "spl": 0.2},
        {"success": 0.4, "spl": 0.1},
        {"success": 0.4, "spl": 0.15},
        {"success": 0.4, "spl": 0.15},
        {"success": 0.1, "spl": 0.9},
    ]
    assert best_checkpoint(reports) == 2
    assert best_checkpoint([{"success": 0.0, "spl": 0.0}] * 3) == 0


def test_savn_default_is_250_episodes_per_room_type():
    assert DEFAULT_EPISODES_PER_ROOM_TYPE == 250


# ------------------------------------------------------------------ the player


class FakeEnv:
    """Episode i lasts 1 + i % 3 steps; obs "step" is the step within the episode."""

    def __init__(self, vector_index, num_envs):
        self.v, self.V, self.count, self.resets = vector_index, num_envs, 0, []

    def reset(self, *, seed=None, options=None):
        self.resets.append(seed)
        self.index = self.v + self.count * self.V
        self.count += 1
        self.t = 0
        return self._obs(), {}

    def _obs(self):
        return {"step": np.array([self.t], np.float32)}

    def step(self, action):
        self.t += 1
        done = self.t >= 1 + self.index % 3
        info = {"scene": f"s{self.index}", "target": "Bowl", "room_type": "kitchen",
                "success": done and action == 5, "shortest_path_length": 2}  # fmt: skip
        if done:
            info.update(path_length=self.t, total_reward=-0.01 * self.t)
        return self._obs(), -0.01, done, False, info


class FakeModule:
    """Recurrent state "h" counts the steps since the state was reset; logits favour Done (5)."""

    def __init__(self):
        self.seen = []

    def get_initial_state(self):
        return {"h": np.zeros(1, np.float32)}

    def eval(self):
        pass

    def forward_exploration(self, batch):
        import torch
        from ray.rllib.core.columns import Columns

        steps, h = batch[Columns.OBS]["step"][:, 0, 0], batch[Columns.STATE_IN]["h"][:, 0]
        self.seen += list(zip(steps.tolist(), h.tolist(), strict=True))
        logits = torch.full((len(h), 1, 6), -20.0)
        logits[:, :, 5] = 20.0
        return {Columns.ACTION_DIST_INPUTS: logits, Columns.STATE_OUT: {"h": (h + 1)[:, None]}}


@pytest.mark.parametrize("num_envs", [1, 2, 3])
def test_the_player_plays_the_first_n_episodes_with_a_fresh_state_each(num_envs):
    envs = [FakeEnv(v, num_envs) for v in range(num_envs)]
    module = FakeModule()
    done = []
    records = play_navigation_episodes(
        module, envs, 7, seed=4, progress=lambda d, t: done.append((d, t))
    )
    assert [r["index"] for r in records] == list(range(7))  # whatever num_envs
    assert [r["episode_length"] for r in records] == [1 + i % 3 for i in range(7)]
    assert all(r["success"] == 1.0 for r in records) and records[0]["spl"] == 1.0
    assert all(step == h for step, h in module.seen)  # the state restarts with each episode
    assert done[-1] == (7, 7) and len(done) == 7
    assert all(env.resets[0] == 4 for env in envs)  # the first reset seeds the sequence


# ------------------------------------------------------------------ trials


def test_find_trials_names_the_bad_path(tmp_path):
    cases = {
        tmp_path / "nope": "no such trial directory",
        tmp_path / "file": "a trial directory is a directory, this is a file",
        tmp_path / "empty_trial": "a trial directory without checkpoints (no checkpoint_NNNNNN)",
        tmp_path / "nothing": "neither a trial directory",
    }
    (tmp_path / "file").write_text("")
    (tmp_path / "empty_trial").mkdir()
    (tmp_path / "empty_trial" / "params.json").write_text("{}")
    (tmp_path / "nothing").mkdir()
    for path, message in cases.items():
        with pytest.raises(AnalysisError, match=re.escape(f"{path}: {message}")):
            find_checkpointed_trials([path])


def test_an_experiment_directory_gives_each_of_its_trials(tmp_path):
    for trial in ("T_b", "T_a"):
        for n in (2, 1):
            (tmp_path / "exp" / trial / f"checkpoint_{n:06d}").mkdir(parents=True)
    trials = find_checkpointed_trials([tmp_path / "exp", tmp_path / "exp" / "T_a"])
    assert [t.name for t, _ in trials] == ["T_a", "T_b"]
    assert [c.name for c in trials[0][1]] == ["checkpoint_000001", "checkpoint_000002"]


# ------------------------------------------------------------------ the table


def synthetic_trial(label, spl, success, reward, name="checkpoint_000003", method=None):
    test = {"episodes": 1000, "spl": spl, "success": success, "total_reward": reward,
            "GreaterThan/1/spl": spl, "GreaterThan/1/success": success,
            "GreaterThan/5/spl": 0.1, "GreaterThan/5/success": 0.25}  # fmt: skip
    val = {"spl": spl + 0.01, "success": success + 0.01}
    return {"label": label, "chosen": f"/r/t/{name}", "chosen_val": val, "val": [val] * 4,
            "test": test, "method": method}  # fmt: skip


HEADER = (
    "| Method | Agent | SPL (%) | Success (%) | Total Reward | Paper SPL (%) "
    "| Paper Success (%) | Paper Total Reward |"
)


def test_the_markdown_table_has_the_papers_columns_in_percent():
    report = {
        "seed": 0,
        "explore": True,
        "trials": [
            synthetic_trial("A3C", 0.143, 0.318, 1.413, method="A3C"),
            synthetic_trial(
                "Dynamic A3C (Sparse DVE)",
                0.154,
                0.365,
                1.638,
                "checkpoint_000010",
                method="Dynamic A3C",
            ),  # fmt: skip
        ],
    }
    text = selection_markdown(report)
    lines = text.splitlines()
    start = lines.index(HEADER)
    assert lines[start + 1 : start + 6] == [
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
        "| A3C | A3C | 14.3 | 31.8 | 1.413 | 14.3 | 31.8 | 1.413 |",
        "| Dynamic A3C | Dynamic A3C (Sparse DVE) | 15.4 | 36.5 | 1.638 | 15.4 | 36.5 | 1.638 |",
        "| SAVN | no run | – | – | – | 15.19 | 37.1 | 1.652 |",
        "| Dynamic SAVN | no run | – | – | – | 14.81 | 38.7 | 1.824 |",
    ]
    assert "1000 test episodes per agent (seed 0, sampled actions)" in text
    assert (
        "| Agent | SPL GreaterThan/1 (%) | Success GreaterThan/1 (%) | SPL GreaterThan/5 (%) "
        "| Success GreaterThan/5 (%) |" in lines
    )
    assert "| A3C | 14.3 | 31.8 | 10.0 | 25.0 |" in lines
    assert "| Dynamic A3C (Sparse DVE) | checkpoint_000010 | 16.4 | 37.5 | 4 |" in lines

    # The pooled rows carry the paper's numbers of their method beside the measured ones.
    assert "| A3C | 1 | 14.3 | 31.8 | 1.413 | 14.3 | 31.8 | 1.413 |" in lines
    assert "| Dynamic A3C | 1 | 15.4 | 36.5 | 1.638 | 15.4 | 36.5 | 1.638 |" in lines


def test_the_papers_rows_pool_each_agents_seeds_as_mean_and_sample_std():
    runs = [
        ("A3C [s0]", "A3C", 0.10, 0.30, 1.0),
        ("Dynamic A3C [s0]", "Dynamic A3C", 0.20, 0.40, 2.0),
        ("A3C [s1]", "A3C", 0.20, 0.50, 2.0),
        ("A3C [s2]", "A3C", 0.30, 0.40, 3.0),
    ]
    trials = []
    for label, agent, spl, success, reward in runs:
        trials.append({**synthetic_trial(label, spl, success, reward), "agent": agent})
    report = {"seed": 0, "explore": True, "trials": trials}
    [a3c, dynamic] = agent_rows(report)
    assert (a3c["agent"], a3c["runs"], dynamic["agent"], dynamic["runs"]) == (
        "A3C",
        3,
        "Dynamic A3C",
        1,
    )
    # By hand: SPL 0.1, 0.2, 0.3 -> mean 0.2, sample std 0.1; success 0.3, 0.5, 0.4 ->
    # 0.4, 0.1; reward 1, 2, 3 -> 2, 1.
    assert a3c["spl_mean"] == pytest.approx(0.2) and a3c["spl_std"] == pytest.approx(0.1)
    assert a3c["success_mean"] == pytest.approx(0.4)
    assert a3c["success_std"] == pytest.approx(0.1)
    assert a3c["total_reward_mean"] == pytest.approx(2.0)
    assert a3c["total_reward_std"] == pytest.approx(1.0)
    assert math.isnan(dynamic["spl_std"])
    lines = selection_markdown(report).splitlines()
    start = lines.index(
        "| Agent | Runs | SPL (%) | Success (%) | Total Reward | Paper SPL (%) "
        "| Paper Success (%) | Paper Total Reward |"
    )
    assert lines[start + 2 : start + 4] == [
        "| A3C | 3 | 20.0 ± 10.0 | 40.0 ± 10.0 | 2.000 ± 1.000 | 14.3 | 31.8 | 1.413 |",
        "| Dynamic A3C | 1 | 20.0 | 40.0 | 2.000 | 15.4 | 36.5 | 1.638 |",
    ]
    # Without "agent" (reports written before it existed) each label is its own agent.
    old = {"seed": 0, "explore": True, "trials": [synthetic_trial("A3C", 0.1, 0.3, 1.0)]}
    assert [r["agent"] for r in agent_rows(old)] == ["A3C"]


def test_a_trials_paper_method_names_its_pooled_row_before_its_agent_label():
    trial = synthetic_trial("Dynamic A3C (Sparse DVE) [t0]", 0.1, 0.2, 1.0)
    assert pooled_name(trial) == "Dynamic A3C (Sparse DVE) [t0]"
    trial["agent"] = "Dynamic A3C (Sparse DVE)"
    assert pooled_name(trial) == "Dynamic A3C (Sparse DVE)"
    trial["method"] = "Dynamic A3C"
    assert pooled_name(trial) == "Dynamic A3C"
