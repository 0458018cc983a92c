"""SAVN and Dynamic SAVN train on the loopback 2-CPU cluster with 2 remote env runners.

On the tiny SAVN-format dataset (tests/navigation/savn_tiny_data.py) and
on MiniWorld: iterations until the learner reports an update, the learned
loss's parameters move (the meta-gradient reaches them), Dynamic SAVN's L_CC
is on, and a checkpoint restores the learned loss.
"""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from dve_rllib.algorithms.cc_loss import DVE_CC_ACTIVE, DVE_CC_LOSS
from dve_rllib.navigation.savn.algorithm import SAVNConfig

pytestmark = pytest.mark.slow

MODULE = "default_policy"
SCENES = ["FloorPlan201_physics", "FloorPlan301", "FloorPlan401"]
TINY_NAV_MODEL = {"lstm_cell_size": 16, "nav_embed_dim": 8, "nav_action_embed_dim": 4}
MAX_EPISODE_STEPS = 12


def savn_config(env_config: dict, value_head: str, **model_config) -> SAVNConfig:
    return (
        SAVNConfig()
        .environment("navigation", env_config=env_config)
        .env_runners(num_env_runners=2, num_envs_per_env_runner=1, rollout_fragment_length=8)
        .learners(num_learners=0)
        .training(train_batch_size_per_learner=32, lr=1e-3)
        # The learner replays whole episodes: max_seq_len above the step limit + 1.
        .rl_module(
            model_config={**TINY_NAV_MODEL, "max_seq_len": MAX_EPISODE_STEPS + 4, **model_config}
        )
        # A large inner step, so that one update visibly moves the learned loss.
        .savn(savn_inner_lr=0.5, savn_window_steps=3, savn_max_inner_steps=2)
        .dve(
            dve_value_head=value_head,
            dve_num_heads=2,
            dve_cc_schedule="always" if value_head == "dve" else "off",
        )
        .reporting(min_time_s_per_iteration=1)
        .debugging(seed=7)
    )


def learned_loss(algo) -> dict[str, torch.Tensor]:
    def weights(learner):
        module = learner.module[MODULE]
        return {n: p.detach().clone() for n, p in module._learned_loss.named_parameters()}

    [result] = list(algo.learner_group.foreach_learner(weights))
    return result.get()


def train_until_an_update(algo, iterations: int = 40) -> dict:
    learner = {}
    for _ in range(iterations):
        result = algo.train()
        learner = result.get("learners", {}).get(MODULE, {})
        if "total_loss" in learner:
            return result
    raise AssertionError(f"no learner update in {iterations} iterations: {sorted(learner)}")


def check_update(algo, before: dict[str, torch.Tensor], result: dict, value_head: str) -> None:
    learner = result["learners"][MODULE]
    assert math.isfinite(learner["total_loss"])
    assert result["env_runners"]["num_env_steps_sampled_lifetime"] > 0
    after = learned_loss(algo)
    read = [n for n in before if ".ll_conv1." in n]  # the parameters SAVN's loss reads
    assert read and all(not torch.equal(before[n], after[n]) for n in read), read
    if value_head == "dve":
        assert learner[DVE_CC_ACTIVE] == 1.0 and math.isfinite(learner[DVE_CC_LOSS])
    else:
        assert learner[DVE_CC_ACTIVE] == 0.0  # the scalar critic (N_b = 1): L_CC off


@pytest.mark.parametrize("value_head", ["scalar", "dve"], ids=["savn", "dynamic_savn"])
def test_savn_iterations_on_savn_format_data(
    ray_session, tmp_path, value_head, write_tiny_savn_dataset
):
    warnings.filterwarnings("ignore", message="no GloVe vector")
    tiny = write_tiny_savn_dataset(tmp_path / "savn")
    env_config = tiny.config(scenes=SCENES, max_episode_steps=MAX_EPISODE_STEPS)
    config = savn_config(env_config, value_head)
    algo = config.build_algo()
    try:
        before = learned_loss(algo)
        result = train_until_an_update(algo)
        check_update(algo, before, result, value_head)
        if value_head == "scalar":
            saved = learned_loss(algo)
            path = algo.save_to_path(str(tmp_path / "checkpoint_000000"))
    finally:
        algo.stop()
    if value_head != "scalar":
        return
    # Checkpoint and restore keep the learned loss.
    restored = config.build_algo()
    try:
        assert any(not torch.equal(saved[n], v) for n, v in learned_loss(restored).items())
        restored.restore_from_path(path)
        back = learned_loss(restored)
    finally:
        restored.stop()
    assert set(back) == set(saved)
    for name, value in saved.items():
        assert torch.equal(back[name], value), name


def test_savn_iteration_on_miniworld(ray_session, tmp_path):
    warnings.filterwarnings("ignore", message="no GloVe vector")
    env_config = {
        "backend": "miniworld",
        "frame_width": 32,
        "frame_height": 32,
        "room_types": ["kitchen"],
        "scenes": ["miniworld_kitchen_1"],
        "cache_dir": str(tmp_path / "lattices"),
        "max_episode_steps": MAX_EPISODE_STEPS,
        "seed": 0,
    }
    algo = savn_config(env_config, "scalar", cnn_channels=(4, 8)).build_algo()
    try:
        before = learned_loss(algo)
        result = train_until_an_update(algo)
        check_update(algo, before, result, "scalar")
    finally:
        algo.stop()
