"""DVEIMPALA (the A3C-style asynchronous stand-in) trains the DVE critic with the same L_CC term."""

from __future__ import annotations

import math

import pytest
import torch

from dve_rllib.algorithms.cc_loss import DVE_CC_ACTIVE, DVE_CC_LOSS
from tests.integration.small import (
    SMALL_NAVIGATION_FRAMES_MODEL,
    check_dve_metrics,
    target_absent_navigation_env,
    tiny_dveimpala_config,
)

pytestmark = pytest.mark.slow


def learner_weights(algo) -> dict[str, torch.Tensor]:
    """The learner's parameters (IMPALA's local env runner module is not synced every update)."""

    def weights(learner):
        module = learner.module["default_policy"]
        return {name: p.detach().clone() for name, p in module.named_parameters()}

    [result] = list(algo.learner_group.foreach_learner(weights))
    return result.get()


def test_impala_iterations_with_the_dve_critic_and_l_cc_on(ray_session):
    config = (
        tiny_dveimpala_config(
            seed=5, dve_value_head="dve", dve_num_heads=3, dve_cc_schedule="always"
        )
        .training(lr=1e-4, entropy_coeff=0.01, vf_loss_coeff=0.5)
        # IMPALA's default iteration lasts at least 10 s; 3 iterations need no more than 2 s each
        # (the loop below goes on until a learner update is reported).
        .reporting(min_time_s_per_iteration=2)
    )
    algo = config.build_algo()
    try:
        before = learner_weights(algo)
        results, learner = [], {}
        for _ in range(60):
            results.append(algo.train())
            learner = results[-1].get("learners", {}).get("default_policy", {})
            if DVE_CC_LOSS in learner and len(results) >= 3:
                break
        after = learner_weights(algo)
        states = [r.get() for r in algo.learner_group.foreach_learner(lambda lr: lr.get_cc_state())]
    finally:
        algo.stop()
    assert DVE_CC_LOSS in learner, f"no learner update reported: {sorted(learner)}"
    assert learner[DVE_CC_ACTIVE] == 1.0
    assert math.isfinite(learner[DVE_CC_LOSS])
    check_dve_metrics(learner, k1=config.dve_k1, k2=config.dve_k2, num_heads=3)
    assert states and all(active for active, _ in states)
    assert results[-1]["dve"]["cc_active"] == 1.0
    assert any(not torch.equal(before[n], after[n]) for n in before)
    assert any(n.startswith("_value_head") and not torch.equal(before[n], after[n]) for n in before)


def test_impala_whose_env_runners_always_fail_ends_with_the_envs_error(
    ray_session, monkeypatch, tmp_path
):
    """Navigation targets absent from the scenes: the trial fails within the bound, with the error.

    The env is built, but its first reset raises (no scene holds a target),
    so every sample of the one env runner fails; RLlib only logs that and
    puts the runner back before every iteration (restart_failed_env_runners),
    and IMPALA would iterate at 0 env steps for ever. The bound is lowered
    from NO_ENV_RUNNER_LIMIT_S's 60 s to keep the test short; the minimum
    count of iterations is the real one.
    """
    import time

    from dve_rllib.algorithms import env_runner_watchdog

    limit = 8.0
    monkeypatch.setattr(env_runner_watchdog, "NO_ENV_RUNNER_LIMIT_S", limit)
    config = (
        tiny_dveimpala_config(
            seed=5,
            env="navigation",
            env_config=target_absent_navigation_env(tmp_path / "lattices"),
            model_config=SMALL_NAVIGATION_FRAMES_MODEL,
        )
        .env_runners(num_envs_per_env_runner=1)
        .reporting(min_time_s_per_iteration=1)
    )
    algo = config.build_algo()
    try:
        started = time.monotonic()
        results = []
        with pytest.raises(env_runner_watchdog.NoEnvRunnerError) as caught:
            for _ in range(300):  # far more iterations than the bound allows
                results.append(algo.train())
        took = time.monotonic() - started
    finally:
        algo.stop()
    assert all(r["env_runners"].get("num_env_steps_sampled_lifetime", 0) == 0 for r in results)
    assert len(results) + 1 >= env_runner_watchdog.NO_ENV_RUNNER_MIN_ITERATIONS
    # The clock starts in the build; the bound plus one iteration (1 s) and the env probe.
    assert limit - 5 <= took <= limit + 30, took
    message = str(caught.value)
    assert message.startswith("no env runner of 1 has sampled a step in "), message
    assert "creating and resetting the env with this trial's env_config raises " in message
    # The env's own error.
    assert "ValueError: no scene among {'kitchen': ['miniworld_kitchen_1']} contains" in message
