"""ppo2's minibatches per epoch (Ppo2MinibatchIterator), despite RLlib's phantom steps."""

import copy

import numpy as np
import pytest
from ray.rllib.core.columns import Columns
from ray.rllib.policy.sample_batch import MultiAgentBatch, SampleBatch
from ray.rllib.utils.minibatch_utils import MiniBatchCyclicIterator

from dve_rllib.algorithms.minibatches import Ppo2MinibatchIterator, split_bounds
from tests.connectors.test_gae import MODULE, _config, learner_and_episodes


def test_split_bounds_are_contiguous_equal_plus_minus_one_and_never_empty():
    assert split_bounds(10, 4) == [(0, 3), (3, 6), (6, 8), (8, 10)]
    assert split_bounds(3, 8) == [(0, 1), (1, 2), (2, 3)]
    with pytest.raises(ValueError, match="parts 0"):
        split_bounds(5, 0)


def _padded_batch(rows: int, seq_len: int = 32) -> MultiAgentBatch:
    seq_lens = np.full(rows, seq_len)
    seq_lens[: rows // 3] = seq_len - 3  # some zero-padded sequences
    data = SampleBatch(
        {"row": np.repeat(np.arange(rows)[:, None], seq_len, 1), Columns.SEQ_LENS: seq_lens},
        _zero_padded=True,
    )
    data.enable_slicing_by_batch_id()
    return MultiAgentBatch({"p": data}, env_steps=int(seq_lens.sum()))


@pytest.mark.parametrize("rows, n", [(66, 4), (65, 4), (64, 4), (130, 8)])
def test_each_epoch_is_n_disjoint_minibatches_covering_every_sequence(rows, n):
    batch = _padded_batch(rows)
    minibatches = list(
        Ppo2MinibatchIterator(batch, num_epochs=3, num_minibatches=n, shuffle_batch_per_epoch=True)
    )
    assert len(minibatches) == 3 * n
    for epoch in range(3):
        seen = np.concatenate(
            [mb.policy_batches["p"]["row"][:, 0] for mb in minibatches[epoch * n : (epoch + 1) * n]]
        )
        assert sorted(seen.tolist()) == list(range(rows))


def test_rllibs_cyclic_iterator_takes_one_more_minibatch_when_phantom_steps_are_counted():
    # 2048 env steps + 32 phantom steps, minibatch_size 512: RLlib yields 5, ppo2 takes 4.
    flat = MultiAgentBatch({"p": SampleBatch({"obs": np.zeros((2080, 2))})}, env_steps=2080)
    assert len(list(MiniBatchCyclicIterator(flat, minibatch_size=512, num_epochs=1))) == 5
    ours = Ppo2MinibatchIterator(
        flat, num_epochs=1, num_minibatches=4, shuffle_batch_per_epoch=False
    )
    assert [len(mb.policy_batches["p"]) for mb in ours] == [520] * 4


def test_the_learner_takes_train_batch_over_minibatch_sgd_steps_per_epoch():
    learner, episodes = learner_and_episodes(_config(use_lstm=True, value_head="dve"))
    optimizer = learner.get_optimizer(MODULE)
    learner.update(
        episodes=copy.deepcopy(episodes),
        timesteps={"num_env_steps_sampled_lifetime": 0},
        num_epochs=2,
        minibatch_size=30,  # train_batch_size_per_learner 60: 2 minibatches per epoch
    )
    steps = {float(state["step"]) for state in optimizer.state.values()}
    assert steps == {4.0}
