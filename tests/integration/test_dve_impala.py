"""DVEIMPALA (the A3C-style asynchronous stand-in) trains the DVE critic with the same L_CC term."""

from __future__ import annotations

import math

import pytest
import torch

from dve_rllib.algorithms.cc_loss import DVE_CC_ACTIVE, DVE_CC_LOSS
from tests.integration.small import check_dve_metrics, tiny_dveimpala_config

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
