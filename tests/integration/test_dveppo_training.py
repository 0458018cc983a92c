"""Real RLlib training on real ProcGen, on the session's local 2-CPU Ray cluster."""

import math

import pytest
import torch

from tests.integration.small import check_dve_metrics, tiny_dveppo_config

pytestmark = pytest.mark.slow


def tiny_config(model_config=None, **dve_options):
    """2 env runners x 2 envs, 128-step batches, the small CNN-LSTM unless ``model_config``."""
    config = tiny_dveppo_config(seed=7, model_config=model_config, **dve_options)
    return config.env_runners(num_env_runners=2).training(lr=5e-4)


# Iterations a test trains at most while it waits for a first finished episode.
MAX_ITERS = 8


def _module_weights(algo):
    module = algo.get_module()
    return {name: p.detach().clone() for name, p in module.named_parameters()}


def test_two_ppo_iterations_with_the_cnn_lstm_module(ray_session):
    # The real IMPALA CNN-LSTM module, at its default size.
    config = tiny_config({"max_seq_len": 16}, dve_value_head="scalar", dve_cc_schedule="off")
    algo = config.build_algo()
    try:
        before = _module_weights(algo)
        results = [algo.train() for _ in range(2)]
        # On until an episode has finished (a bounded number of iterations), so
        # that the navigation efficiency below is always checked.
        while "episode_len_mean" not in results[-1]["env_runners"] and len(results) < MAX_ITERS:
            results.append(algo.train())
        after = _module_weights(algo)
    finally:
        algo.stop()
    last = results[-1]
    assert last["training_iteration"] == len(results) >= 2
    assert last["env_runners"]["num_env_steps_sampled_lifetime"] >= 256
    learner = last["learners"]["default_policy"]
    for key in ("policy_loss", "vf_loss", "entropy"):
        assert math.isfinite(learner[key]), key
    # Scalar critic: one head, attention identically 1.
    assert learner["dve_confusion"] == pytest.approx(1.0)
    assert any(not torch.equal(before[name], after[name]) for name in before)
    runners = last["env_runners"]
    assert "episode_len_mean" in runners, f"no episode finished in {len(results)} iterations"
    assert last["dve"]["train_navigation_efficiency_x1e-2"] == pytest.approx(
        100 * runners["episode_return_mean"] / runners["episode_len_mean"]
    )
    assert not any(name.startswith("_value_head.alpha") for name in after)


def _reward_normalization_stats(algo, remote=False):
    """The NormalizeRewards statistics of the local env runner, or of each remote one."""
    from dve_rllib.connectors.reward_normalization import env_runner_stats

    if remote:
        return algo.env_runner_group.foreach_env_runner(env_runner_stats, local_env_runner=False)
    return env_runner_stats(algo.env_runner_group.local_env_runner)


def test_sparse_dve_logs_its_metrics_and_the_switch_survives_restore(ray_session, tmp_path):
    # Reward normalisation on, with its statistics merged from 2 env runners.
    config = tiny_config(
        dve_value_head="dve", dve_num_heads=3, dve_cc_schedule="after", dve_cc_after_env_steps=200
    ).training(reward_normalization=True)
    algo = config.build_algo()
    try:
        results = [algo.train(), algo.train()]
        # On until an episode has finished (a bounded number of iterations), so
        # that the raw returns below are always checked.
        while "episode_return_max" not in results[-1]["env_runners"] and len(results) < MAX_ITERS:
            results.append(algo.train())
        first, second, last = results[0], results[1], results[-1]
        # Every env step of both env runners counted exactly once in the merged statistics.
        stats = _reward_normalization_stats(algo)
        sampled = last["env_runners"]["num_env_steps_sampled_lifetime"]
        assert stats["count"] == pytest.approx(sampled + 1e-4)
        assert _reward_normalization_stats(algo, remote=True) == [stats, stats]
        # The reported returns are the game's raw ones (CoinRun pays 0 or 10), not
        # the normalised rewards the learner trains on.
        runners = last["env_runners"]
        assert "episode_return_max" in runners, f"no episode finished in {len(results)} iterations"
        assert runners["episode_return_max"] in (0.0, 10.0)
        learner = last["learners"]["default_policy"]
        assert first["dve"]["cc_active"] == 0.0  # 128 < 200 env steps
        assert second["dve"]["cc_active"] == 1.0  # switched after the 2nd iteration
        switch_step = second["dve"]["cc_switch_env_step"]
        assert switch_step >= 200 and last["dve"]["cc_switch_env_step"] == switch_step
        for key in ("dve_confusion", "dve_contribution", "dve_cc_loss", "dve_cc_active"):
            assert math.isfinite(learner[key]), key
        check_dve_metrics(learner, k1=config.dve_k1, k2=config.dve_k2, num_heads=3)
        usage = [learner[f"dve_head_usage_{i}"] for i in range(3)]
        assert sum(usage) == pytest.approx(1.0, abs=1e-5)
        checkpoint = algo.save_to_path(str(tmp_path / "ckpt"))
    finally:
        algo.stop()

    # Restore the way Tune does (Trainable.load_checkpoint) into a fresh algorithm.
    restored = config.build_algo()
    try:
        assert restored.train()["learners"]["default_policy"]["dve_cc_active"] == 0.0
        restored.load_checkpoint(checkpoint)
        # The reward statistics come back with the checkpoint, on every env runner.
        assert _reward_normalization_stats(restored) == stats
        assert _reward_normalization_stats(restored, remote=True) == [stats, stats]
        cc_state = [
            call.get()
            for call in restored.learner_group.foreach_learner(lambda lrn: lrn.get_cc_state())
        ]
        assert cc_state == [(True, switch_step)]
        third = restored.train()
        assert third["learners"]["default_policy"]["dve_cc_active"] == 1.0
        assert third["dve"]["cc_switch_env_step"] == switch_step
        # The schedule's own step count continues from the checkpoint.
        assert third["dve"]["env_steps"] == (
            last["dve"]["env_steps"] + third["env_runners"]["num_env_steps_sampled"]
        )
    finally:
        restored.stop()


def test_always_schedule_trains_with_cc_on_from_the_first_update(ray_session):
    # The schedule is the learner's: sampling in the driver (no env runner actors) will do.
    config = tiny_config(dve_value_head="dve", dve_num_heads=2, dve_cc_schedule="always")
    algo = config.env_runners(num_env_runners=0).build_algo()
    try:
        result = algo.train()
    finally:
        algo.stop()
    learner = result["learners"]["default_policy"]
    assert learner["dve_cc_active"] == 1.0
    assert learner["dve_cc_switch_env_step"] == 0
