"""Determinism: the same config and seed give the same first iterations.

One remote env runner (2 ProcGen envs), one local learner, on the session's
loopback cluster; two algorithms built one after the other from the same
config. RLlib seeds env runner i with seed + i: its envs' first
``reset(seed=...)`` (the project's ProcGen env turns that into procgen's
``rand_seed``) and torch/numpy/random (``update_global_seed_if_necessary``,
also in the learner);
with one env runner nothing depends on the order in which Ray delivers
results. See docs/scaling.md, "Determinism".
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from tests.integration.small import COINRUN_LEVELS, tiny_dveppo_config

pytestmark = pytest.mark.slow

MODULE = "default_policy"
LEARNER_KEYS = (
    "total_loss",
    "policy_loss",
    "vf_loss",
    "entropy",
    "mean_kl_loss",
    "dve_confusion",
    "dve_contribution",
    "dve_cc_loss",
)
RUNNER_KEYS = ("num_episodes", "episode_return_mean", "episode_len_mean", "num_env_steps_sampled")


def config(seed: int):
    """One remote env runner, 2 envs x 48 steps: a 192-step batch in 3 minibatches, 2 epochs."""
    return (
        tiny_dveppo_config(
            seed=seed, dve_value_head="dve", dve_num_heads=3, dve_cc_schedule="always"
        )
        .env_runners(num_env_runners=1, rollout_fragment_length=48)
        .training(train_batch_size_per_learner=192, num_epochs=2, lr=5e-4)
    )


def first_iteration(seed: int) -> dict:
    algo = config(seed).build_algo()
    try:
        result = algo.train()
        weights = algo.get_module().state_dict()
    finally:
        algo.stop()
    learner = result["learners"][MODULE]
    runners = result["env_runners"]
    return {
        "learner": {key: learner[key] for key in LEARNER_KEYS},
        "env_runners": {key: runners.get(key) for key in RUNNER_KEYS},
        "weights": _digest(weights),
    }


def initial_weights(seed: int) -> str:
    """The digest of a learner's initial weights for ``seed`` (no env runner, no Ray)."""
    from dve_rllib.procgen.env import ProcgenEnv

    env = ProcgenEnv(COINRUN_LEVELS)
    try:
        learner = config(seed).build_learner(env=env)
    finally:
        env.close()
    return _digest(learner.module[MODULE].state_dict())


def _digest(weights: dict) -> str:
    digest = hashlib.sha256()
    for name in sorted(weights):
        digest.update(weights[name].detach().cpu().numpy().tobytes())
    return digest.hexdigest()


def test_same_seed_same_first_iteration_other_seed_differs(ray_session):
    first, again = first_iteration(5), first_iteration(5)

    assert first["env_runners"]["num_env_steps_sampled"] >= 192
    # Whether an episode ends within the 96 steps of each env depends on the
    # seed's actions; the returns of those that did are compared here, and the
    # sampled data as a whole through the learner's losses and the weights.
    assert again["env_runners"] == first["env_runners"]
    for key, value in first["learner"].items():
        assert np.isfinite(value), key
        assert again["learner"][key] == pytest.approx(value, rel=1e-6, abs=1e-6), key
    assert again["weights"] == first["weights"]

    # Another seed: other initial weights (a learner only; training it as well
    # would cost the suite another algorithm for what the weights already show).
    assert initial_weights(6) != initial_weights(5) == initial_weights(5)
