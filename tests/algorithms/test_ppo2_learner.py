"""The learner's PPO loss: RLlib's exactly in "rllib"/"batch" mode, ppo2's otherwise; Adam epsilon."""

import copy

import pytest
import torch
from ray.rllib.algorithms.ppo.torch.ppo_torch_learner import PPOTorchLearner
from ray.rllib.core.columns import Columns

from dve_rllib.algorithms.ppo2_learner import PPO2TorchLearner
from dve_rllib.rllib_private import learner_connector
from tests.connectors.test_gae import MODULE, _batches, _config


@pytest.fixture(scope="module", params=["scalar", "dve"])
def learner_and_batch(request):
    learner, (batch, _) = _batches(_config(use_lstm=True, value_head=request.param))
    return learner, batch


def _loss(learner, batch, **options):
    config = learner.config.copy(copy_frozen=False)
    for name, value in options.items():
        setattr(config, name, value)
    fwd_out = learner.module[MODULE].forward_train(batch)
    loss = PPO2TorchLearner.compute_loss_for_module(
        learner, module_id=MODULE, config=config, batch=batch, fwd_out=fwd_out
    )
    return loss, config, fwd_out


def test_rllib_mode_is_rllibs_own_ppo_loss(learner_and_batch):
    learner, batch = learner_and_batch
    ours, config, fwd_out = _loss(
        learner, batch, value_clipping="rllib", advantage_normalization="batch", vf_clip_param=0.05
    )
    assert config.use_kl_loss  # RLlib's default: the KL term is compared too
    theirs = PPOTorchLearner.compute_loss_for_module(
        learner, module_id=MODULE, config=config, batch=batch, fwd_out=fwd_out
    )
    torch.testing.assert_close(ours, theirs)


def test_ppo2_clipping_acts_only_when_the_value_moved_from_v_old(learner_and_batch):
    learner, batch = learner_and_batch
    # Weights unchanged since the rollout: V = V_old, so nothing is clipped.
    ppo2, _, _ = _loss(learner, batch, value_clipping="ppo2")
    plain, _, _ = _loss(learner, batch, value_clipping="none")
    torch.testing.assert_close(ppo2, plain)
    # V_old far from V: ppo2 clips (the loss changes), the plain loss does not.
    moved = dict(batch)
    moved[Columns.VF_PREDS] = batch[Columns.VF_PREDS] + 5.0
    ppo2_moved, _, _ = _loss(learner, moved, value_clipping="ppo2")
    plain_moved, _, _ = _loss(learner, moved, value_clipping="none")
    torch.testing.assert_close(plain_moved, plain)
    assert ppo2_moved > ppo2 + 1.0


def test_minibatch_advantage_normalisation_ignores_the_scale_of_the_advantages(learner_and_batch):
    learner, batch = learner_and_batch
    rescaled = dict(batch)
    rescaled[Columns.ADVANTAGES] = 3.0 * batch[Columns.ADVANTAGES] + 1.0
    per_minibatch = [
        _loss(learner, b, advantage_normalization="minibatch")[0] for b in (batch, rescaled)
    ]
    per_batch = [_loss(learner, b, advantage_normalization="batch")[0] for b in (batch, rescaled)]
    torch.testing.assert_close(per_minibatch[0], per_minibatch[1])
    assert not torch.allclose(per_batch[0], per_batch[1])


def test_adam_uses_the_configured_epsilon(learner_and_batch):
    learner, _ = learner_and_batch
    assert learner.config.adam_epsilon == 1e-5
    optimizer = learner.get_optimizer(MODULE)
    assert isinstance(optimizer, torch.optim.Adam)
    assert optimizer.defaults["eps"] == 1e-5


def test_the_pipeline_keeps_v_old_and_uses_normalised_rewards_only_when_asked():
    names = lambda learner: [type(c).__name__ for c in learner_connector(learner).connectors]  # noqa: E731
    plain, _ = _batches(_config(use_lstm=False, value_head="scalar"))
    assert "GAEFromRolloutValues" in names(plain)  # the default: values from the rollout
    recompute = copy.deepcopy(_config(use_lstm=False, value_head="scalar")).training(
        values_from_rollout=False
    )
    assert "GAEWithValuePredictions" in names(_batches(recompute)[0])
    assert "GeneralAdvantageEstimation" not in names(plain)
    assert "UseNormalizedRewards" not in names(plain)
    config = copy.deepcopy(_config(use_lstm=False, value_head="scalar")).training(
        reward_normalization=True
    )
    normalised, (batch, _) = _batches(config)
    # CartPole pays 1 per step; normalised, each is 1 / sqrt(var + 1e-8), clipped to 10
    # (the first steps, where the running variance is still tiny). The rewards the
    # loss sees are checked first: the piece's place in the pipeline only says why.
    rewards = batch[Columns.REWARDS][batch[Columns.LOSS_MASK].bool()]
    assert (rewards > 0.0).all() and (rewards <= 10.0).all()
    assert rewards.max() == 10.0 and rewards.min() < 0.5
    assert names(normalised)[0] == "UseNormalizedRewards"


def test_ppo2_config_trains_without_dve():
    # The paper's baseline on its own: RLlib's PPO + ppo2's learner, no DVE options.
    from dve_rllib import PPO2Config
    from tests.connectors.test_gae import learner_and_episodes

    config = (
        PPO2Config()
        .environment("short_cartpole")
        .env_runners(num_env_runners=0, num_envs_per_env_runner=3, rollout_fragment_length=20)
        .training(train_batch_size_per_learner=60, minibatch_size=30, num_epochs=1)
        .rl_module(model_config={"encoder": "mlp", "mlp_hiddens": (8,), "lstm_cell_size": 8})
        .debugging(seed=0)
    )
    learner, episodes = learner_and_episodes(config)
    assert type(learner) is PPO2TorchLearner
    assert "GAEFromRolloutValues" in [type(c).__name__ for c in learner_connector(learner)]
    results = learner.update(episodes=episodes)
    module_results = results[MODULE]
    assert torch.isfinite(torch.as_tensor(module_results["total_loss"].peek()))
    assert not any(key.startswith("dve_") for key in module_results)
