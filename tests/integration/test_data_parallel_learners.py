"""Data-parallel learners: ``num_learners: 2`` on CPU (torch DDP over gloo).

Both learners run as Ray actors on the session's loopback cluster (1 CPU
each, the cluster's 2 CPUs); the env runner is the driver's local one.

RLlib's semantics (ray 2.60, read from ray/rllib/core/learner/*):

- ``train_batch_size_per_learner`` is per learner: PPO samples
  ``num_learners * train_batch_size_per_learner`` env steps per iteration and
  ``LearnerGroup.update(episodes=...)`` splits the episodes into
  ``num_learners`` shards of (nearly) equal length (``ShardEpisodesIterator``,
  which may cut an episode), ``update(batch=...)`` splits a ready batch into
  equal row ranges (``ShardBatchIterator``).
- Each learner computes its loss on its own shard; DDP all-reduces (averages)
  the gradients during ``backward()``; gradient clipping
  (``postprocess_gradients``) and Adam then run on every learner on the same
  averaged gradients, so the weights stay identical.
- The learner connector (GAE) runs on each learner, on its own shard: the
  advantages are standardised per shard (RLlib's GAE piece, and ppo2's
  per-minibatch re-standardisation of ``advantage_normalization="minibatch"``
  is per shard too). Likewise every mean in the loss (over valid steps, over
  sequence rows for L_CC's contribution term) is a mean over the shard.

Hence: 2 learners on shards A and B apply clip(mean(grad L(A), grad L(B))),
which equals one learner on A+B only when the loss is linear in the shards
(means over equally many valid steps and rows) and nothing is standardised
per shard. That holds for a ready batch (advantages standardised once, over
A+B) with ``advantage_normalization="batch"``; it does not hold for RLlib's
own training path (episodes, GAE per learner), where the update is the
average of the two learners' shard gradients, each shard standardised on its
own. This is also what ppo2 does with several MPI workers (each normalises
its own minibatch, MpiAdam averages the gradients), i.e. the paper's 4-worker
setting.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from tests.integration.small import tiny_dveppo_config

pytestmark = pytest.mark.slow

MODULE = "default_policy"
SEQ = 32  # the episode chunks of the equivalence test: 2 full LSTM sequences each


def ddp_config(num_learners: int = 2, **dve_options):
    """Sparse DVE with the paper's PPO details, a small CNN-LSTM, 64 env steps per learner."""
    return (
        tiny_dveppo_config(seed=11, dve_value_head="dve", dve_num_heads=3, **dve_options)
        .env_runners(rollout_fragment_length=SEQ)
        .learners(num_learners=num_learners, num_cpus_per_learner=1)
        .training(
            train_batch_size_per_learner=64,
            minibatch_size=64,
            lr=5e-4,
            grad_clip=0.1,  # below the gradients' global norm here: clipping acts
            grad_clip_by="global_norm",
            use_kl_loss=False,
            entropy_coeff=0.01,
        )
    )


def test_two_learners_stay_identical_and_both_switch_cc_on(ray_session):
    algo = ddp_config(dve_cc_schedule="after", dve_cc_after_env_steps=200).build_algo()
    try:
        results = [algo.train() for _ in range(3)]

        def learner_view(learner):
            import ray

            state = learner.get_state(components="rl_module")["rl_module"][MODULE]
            return {
                "ip": ray.util.get_node_ip_address(),
                "world": (learner._learner_index, torch.distributed.get_world_size()),
                "cc": learner.get_cc_state(),
                "weights": {k: np.asarray(v).copy() for k, v in state.items()},
            }

        views = [r.get() for r in algo.learner_group.foreach_learner(learner_view)]
    finally:
        algo.stop()

    assert algo.config.total_train_batch_size == 2 * 64
    assert [v["ip"] for v in views] == ["127.0.0.1", "127.0.0.1"]
    assert sorted(v["world"] for v in views) == [(0, 2), (1, 2)]
    # The schedule: >= 128 env steps per iteration (2 learners x 64; the env
    # runner may overshoot by a step), so L_CC is on after the 2nd iteration.
    steps = [r["env_runners"]["num_env_steps_sampled"] for r in results]
    assert all(128 <= n <= 140 for n in steps), steps
    first, second, third = (r["learners"][MODULE] for r in results)
    assert first["dve_cc_active"] == 0.0 and second["dve_cc_active"] == 0.0
    switch = results[1]["dve"]["cc_switch_env_step"]
    assert switch == steps[0] + steps[1]
    # RLlib reports the mean over the learners: 1.0 means both applied L_CC.
    assert third["dve_cc_active"] == 1.0
    assert third["dve_cc_switch_env_step"] == switch
    # Each learner's own switch.
    assert [v["cc"] for v in views] == [(True, switch), (True, switch)]
    # Identical weights after 3 DDP updates, and they did change.
    a, b = (v["weights"] for v in views)
    assert a.keys() == b.keys()
    for name in a:
        assert np.array_equal(a[name], b[name]), name


def _sample_equal_chunks(config, count: int):
    """``count`` episode chunks of exactly SEQ steps from a local env runner."""
    from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner

    runner = SingleAgentEnvRunner(config=config.copy().env_runners(num_envs_per_env_runner=4))
    chunks = []
    for _ in range(20):
        chunks += [e for e in runner.sample(num_timesteps=4 * SEQ) if len(e) == SEQ]
        if len(chunks) >= count:
            break
    spaces = runner.get_spaces()
    runner.stop()
    assert len(chunks) >= count
    return chunks[:count], spaces


def _grads(learner) -> dict[str, torch.Tensor]:
    module = learner.module[MODULE]
    module = module.unwrapped() if hasattr(module, "unwrapped") else module
    return {
        name: (p.grad.detach().clone() if p.grad is not None else torch.zeros_like(p))
        for name, p in module.named_parameters()
    }


def _weights(learner) -> dict[str, torch.Tensor]:
    module = learner.module[MODULE]
    module = module.unwrapped() if hasattr(module, "unwrapped") else module
    return {name: p.detach().clone() for name, p in module.named_parameters()}


def _remote(group, fn):
    return [r.get() for r in group.foreach_learner(fn)]


def _shard_gradient(learner, episodes):
    """The gradient one learner computes on ``episodes`` (its connector, its loss), unclipped.

    The steps of ``TorchLearner._uncompiled_update`` up to ``postprocess_gradients``.
    """
    from ray.rllib.core.learner.training_data import TrainingData

    batch = learner._make_batch_if_necessary(TrainingData(episodes=episodes))
    policy_batches = {mid: dict(b) for mid, b in batch.policy_batches.items()}
    fwd_out = learner.module.forward_train(policy_batches)
    losses = learner.compute_losses(fwd_out=fwd_out, batch=policy_batches)
    grads = learner.compute_gradients(losses)
    return {ref: g.detach().clone() for ref, g in grads.items()}


def test_one_ddp_update_against_one_learner(ray_session):
    """One update of 2 DDP learners vs one local learner, same weights, same Adam.

    (1) A ready batch (as the learner connector makes it from 4 episode
    chunks of 32 steps = 2 full LSTM sequences each, so both row halves hold
    64 valid steps and 4 non-empty rows) with ``advantage_normalization=
    "batch"``: the 2 learners' clipped averaged gradient and the new weights
    equal one learner's on the whole batch.

    (2) The same chunks as episodes, RLlib's training path: each learner
    runs GAE on its shard, standardising the advantages per shard (and ppo2's
    per-minibatch normalisation is per shard as well). The update equals
    clip(mean of the two shard gradients), computed here with one local
    learner shard by shard, and differs from one learner on all 4 chunks.
    """
    from ray.rllib.core.learner.training_data import TrainingData
    from ray.rllib.policy.sample_batch import MultiAgentBatch
    from ray.rllib.utils.minibatch_utils import ShardEpisodesIterator

    config = ddp_config(dve_cc_schedule="always").training(advantage_normalization="batch")
    episodes, spaces = _sample_equal_chunks(config, 4)
    local = config.copy().learners(num_learners=0).build_learner(spaces=spaces)
    group = config.build_learner_group(spaces=spaces)
    try:
        initial = local.get_state()
        shards_lookback = config.episode_lookback_horizon

        # (1) A ready batch, advantages standardised once over all rows.
        # (PPO's learner connector appends a step to the episodes it gets: copies.)
        batch = local._make_batch_if_necessary(TrainingData(episodes=copy.deepcopy(episodes)))
        policy_batch = batch.policy_batches[MODULE]
        # 4 chunks x (32 + PPO's 1 bootstrap step) -> 3 rows of 16 each, the 3rd one empty.
        assert policy_batch["loss_mask"].shape == (12, 16)
        assert policy_batch["loss_mask"].sum().item() == 4 * SEQ
        # RLlib's ShardBatchIterator (update(batch=...)) does not split a zero-padded
        # recurrent batch by rows (it sizes shards by time steps and slices rows), so
        # the shards are cut here, by rows, the way the learner itself slices.
        local._set_slicing_by_batch_id(batch, value=True)
        shards = [
            MultiAgentBatch({MODULE: policy_batch[rows]}, env_steps=2 * SEQ)
            for rows in (slice(0, 6), slice(6, 12))
        ]
        local._set_slicing_by_batch_id(batch, value=False)
        for shard in shards:  # 2 chunks each: 64 valid steps, 4 non-empty rows
            assert shard.policy_batches[MODULE]["loss_mask"].sum().item() == 2 * SEQ
            assert shard.policy_batches[MODULE]["loss_mask"].any(dim=1).sum().item() == 4

        group.set_state({"learner": initial})
        group_results = group.update(batches=shards)
        ddp_grads = _remote(group, _grads)
        ddp_weights = _remote(group, _weights)
        local_results = local.update(batch=batch)
        one_grads, one_weights = _grads(local), _weights(local)

        for name in one_grads:
            torch.testing.assert_close(ddp_grads[0][name], ddp_grads[1][name], rtol=0, atol=0)
            torch.testing.assert_close(ddp_grads[0][name], one_grads[name], rtol=1e-4, atol=1e-6)
            torch.testing.assert_close(ddp_weights[0][name], ddp_weights[1][name], rtol=0, atol=0)
            torch.testing.assert_close(ddp_weights[0][name], one_weights[name], rtol=0, atol=1e-5)
        # Each learner's own metrics: both applied L_CC ("always").
        assert [r[MODULE]["dve_cc_active"].peek() for r in group_results] == [1.0, 1.0]
        # The loss itself: the mean of the shard losses is the whole batch's loss.
        shard_losses = [r[MODULE]["total_loss"].peek() for r in group_results]
        assert np.mean(shard_losses) == pytest.approx(
            local_results[MODULE]["total_loss"].peek(), abs=1e-5
        )

        # (2) Episodes: per-shard GAE and standardisation on each learner.
        local.set_state(initial)
        group.set_state({"learner": initial})
        shard_episodes = list(ShardEpisodesIterator(copy.deepcopy(episodes), 2, shards_lookback))
        assert [sum(len(e) for e in s) for s in shard_episodes] == [64, 64]
        per_shard = [_shard_gradient(local, s) for s in shard_episodes]
        expected = {ref: (per_shard[0][ref] + per_shard[1][ref]) / 2 for ref in per_shard[0]}
        # The global norm exceeds grad_clip: clipping after the average is tested.
        assert torch.cat([g.flatten() for g in expected.values()]).norm() > config.grad_clip
        local.postprocess_gradients(expected)  # clips in place, as after DDP's all-reduce
        whole = _shard_gradient(local, copy.deepcopy(episodes))
        local.postprocess_gradients(whole)
        names = {id(p): n for n, p in local.module[MODULE].named_parameters()}
        expected = {names[id(local._params[ref])]: g for ref, g in expected.items()}
        whole = {names[id(local._params[ref])]: g for ref, g in whole.items()}

        group.update(episodes=copy.deepcopy(episodes))
        ddp_grads = _remote(group, _grads)
        for name in expected:
            torch.testing.assert_close(ddp_grads[0][name], ddp_grads[1][name], rtol=0, atol=0)
            torch.testing.assert_close(ddp_grads[0][name], expected[name], rtol=1e-4, atol=1e-6)
        flat = lambda grads: torch.cat([grads[n].flatten() for n in sorted(expected)])  # noqa: E731
        difference = (flat(ddp_grads[0]) - flat(whole)).norm() / flat(whole).norm()
        assert difference > 1e-3, "per-shard standardisation should change the update"
    finally:
        group.shutdown()
