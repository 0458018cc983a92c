"""The one factory for the tests' tiny algorithm configs: CoinRun levels and a small CNN-LSTM.

``tiny_dveppo_config`` and ``tiny_dveimpala_config`` give a config that trains in
seconds on the session's 2-CPU cluster; a test chains RLlib's own setters for
what its assertions depend on (env runners, batch sizes, learning rate).
The DVE options are passed by their YAML keys (``dve_value_head``,
``dve_num_heads``, ``dve_cc_schedule``, ...), the one name a YAML, the config
attribute and ``.dve(...)`` share.
"""

from __future__ import annotations

import math
from typing import Any

import pytest

COINRUN_LEVELS = {
    "env_name": "coinrun",
    "distribution_mode": "easy",
    "num_levels": 50,
    "level_split": "train",
}
# The module's structure (IMPALA CNN -> LSTM -> heads) at a size that trains in seconds.
SMALL_MODEL = {
    "cnn_channels": (4, 8, 8),
    "cnn_out_dim": 32,
    "lstm_cell_size": 16,
    "max_seq_len": 16,
}


# SAVN's navigation module on 32x32 MiniWorld frames, small.
SMALL_NAVIGATION_FRAMES_MODEL = {
    "cnn_channels": [4, 8],  # 32 -> 16 -> 8: still >= the encoder's 7x7 grid
    "lstm_cell_size": 16,
    "max_seq_len": 16,
    "nav_embed_dim": 8,
    "nav_action_embed_dim": 4,
}


def target_absent_navigation_env(cache_dir) -> dict:
    """A MiniWorld env_config the driver's check accepts but whose env runners cannot start.

    The target is a kitchen class, but the one scene holds only a bowl, a garbage
    can and a toaster: the env is built and its first reset raises.
    """
    return {
        "backend": "miniworld",
        "frame_width": 32,
        "frame_height": 32,
        "room_types": ["kitchen"],
        "scenes": ["miniworld_kitchen_1"],
        "targets": ["Fridge"],
        "cache_dir": str(cache_dir),
        "seed": 0,
    }


def tiny_dveppo_config(
    *,
    seed: int,
    env: str = "procgen",
    env_config: dict | None = None,
    model_config: dict | None = None,
    **dve_options: Any,
):
    """DVEPPO sampling in the driver (2 envs x 32 steps), one local learner, 128-step batches.

    Args:
        seed: ``.debugging(seed=...)``.
        env: the registered env; ``"procgen"`` (default) steps its envs in one
            ProcGen vector env.
        env_config: defaults to ``COINRUN_LEVELS`` for ProcGen.
        model_config: defaults to ``SMALL_MODEL``.
        **dve_options: DVE options by their YAML keys, e.g. ``dve_num_heads=3``.
    """
    from dve_rllib import DVEPPOConfig

    config = _tiny(DVEPPOConfig(), seed, env, env_config, model_config, dve_options)
    return config.env_runners(
        num_env_runners=0, num_envs_per_env_runner=2, rollout_fragment_length=32
    ).training(train_batch_size_per_learner=128, minibatch_size=64, num_epochs=1)


def tiny_dveimpala_config(
    *,
    seed: int,
    env: str = "procgen",
    env_config: dict | None = None,
    model_config: dict | None = None,
    **dve_options: Any,
):
    """DVEIMPALA with one remote env runner (2 envs x 16 steps), one local learner, 64-step batches.

    Args: as :func:`tiny_dveppo_config`'s.
    """
    from dve_rllib import DVEIMPALAConfig

    config = _tiny(DVEIMPALAConfig(), seed, env, env_config, model_config, dve_options)
    return config.env_runners(
        num_env_runners=1, num_envs_per_env_runner=2, rollout_fragment_length=16
    ).training(train_batch_size_per_learner=64)


def _tiny(config, seed, env, env_config, model_config, dve_options):
    unknown = [key for key in dve_options if not key.startswith("dve_") or not hasattr(config, key)]
    assert not unknown, f"not DVE options: {unknown}"
    if env_config is None and env == "procgen":
        env_config = COINRUN_LEVELS
    config = (
        config.environment(env, env_config=dict(env_config or {}))
        .learners(num_learners=0)
        .rl_module(model_config=dict(SMALL_MODEL if model_config is None else model_config))
        .debugging(seed=seed)
    )
    if env == "procgen":
        config = config.env_runners(gym_env_vectorize_mode="vector_entry_point")
    # The YAML keys: the same before and after the setter arguments took the dve_ names.
    config.update_from_dict(dve_options)
    return config


def tiny_experiment_spec(
    name: str,
    *,
    run: str = "DVEPPO",
    stop: dict | None = None,
    checkpoint_config: dict | None = None,
    **config: Any,
) -> dict:
    """One experiment of an ``rllib train file`` YAML, as a dict: tiny DVEPPO-sized settings.

    The trial samples in its own process (``num_env_runners: 0``, 1 CPU of the
    session's 2), 128-step batches, the small CNN-LSTM, a 2-head DVE critic.

    Args:
        name: the experiment's name (its directory under the storage path).
        run: the registered algorithm.
        stop: the stop criteria; ``{"training_iteration": 1}`` by default.
        checkpoint_config: the YAML's ``checkpoint_config`` (left out if None).
        **config: keys of the experiment's ``config`` to add or replace.
    """
    experiment: dict[str, Any] = {
        "env": "procgen",
        "run": run,
        "stop": dict(stop or {"training_iteration": 1}),
        "config": {
            "env_config": {"env_name": "coinrun", "distribution_mode": "easy", "num_levels": 10},
            "num_env_runners": 0,
            "num_envs_per_env_runner": 2,
            "rollout_fragment_length": 64,
            "gym_env_vectorize_mode": "vector_entry_point",
            "train_batch_size_per_learner": 128,
            "minibatch_size": 64,
            "num_epochs": 1,
            "model_config": {
                key: list(value) if isinstance(value, tuple) else value
                for key, value in SMALL_MODEL.items()
            },
            "dve_value_head": "dve",
            "dve_num_heads": 2,
            "seed": 3,
            **config,
        },
    }
    if checkpoint_config is not None:
        experiment["checkpoint_config"] = dict(checkpoint_config)
    return {name: experiment}


def check_dve_metrics(learner: dict, *, k1: float, k2: float, num_heads: int) -> None:
    """Checks that tie the logged DVE metrics of one update to each other and to the head.

    On the same attention alpha and mask, the learner logs the confusion
    mean_t(delta_t), the contribution mean_rows(sum_i rho_i^2) and
    L_CC = k1 mean_t(log delta_t) + k2 mean_rows(log sum_i rho_i^2). log is concave,
    so (Jensen) L_CC <= k1 log(confusion) + k2 log(contribution), with equality only
    for a constant delta: a metric computed on another tensor, or with k1 and k2
    exchanged, breaks it. A head of barely trained hypotheses attends almost,
    not exactly, uniformly: delta near 1, and rho_i near 1 / N_b for each head.
    """
    delta, rho_sq, cc_loss = (
        learner["dve_confusion"],
        learner["dve_contribution"],
        learner["dve_cc_loss"],
    )
    assert 0.9 < delta < 1.0 - 1e-6, delta
    assert 1.0 / num_heads - 0.05 < rho_sq < 1.0 / num_heads + 0.05, rho_sq
    bound = k1 * math.log(delta) + k2 * math.log(rho_sq)
    assert cc_loss <= bound + 1e-5, (cc_loss, bound)
    # Near-uniform attention: the bound is nearly tight (both terms near their means).
    assert cc_loss == pytest.approx(bound, abs=0.05)
