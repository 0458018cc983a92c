"""DVEPPO's GAE connectors: RLlib's advantages and targets, plus V_old, on real sampled episodes.

Both pieces, the value pass (``GAEWithValuePredictions``) and the env
runners' values (``GAEFromRolloutValues``), against RLlib's own
``GeneralAdvantageEstimation`` on the same episodes with the same weights.
"""

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch
from ray.rllib.connectors.learner.general_advantage_estimation import (
    GeneralAdvantageEstimation,
)
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
from ray.tune.registry import register_env

from dve_rllib import DVEPPOConfig
from dve_rllib.rllib_private import learner_connector

MODULE = "default_policy"


def _short_cartpole(config):
    # Short time limit: the sample has terminated, truncated and continuing chunks.
    return gym.make("CartPole-v1", max_episode_steps=25)


def _config(use_lstm: bool, value_head: str, values_from_rollout: bool = True) -> DVEPPOConfig:
    return (
        DVEPPOConfig()
        .environment("short_cartpole")
        .env_runners(num_env_runners=0, num_envs_per_env_runner=3, rollout_fragment_length=20)
        .training(
            train_batch_size_per_learner=60,
            minibatch_size=30,
            num_epochs=1,
            values_from_rollout=values_from_rollout,
        )
        .rl_module(
            model_config={
                "encoder": "mlp",
                "mlp_hiddens": (8,),
                "use_lstm": use_lstm,
                "lstm_cell_size": 8,
                "max_seq_len": 7,
            }
        )
        .dve(dve_value_head=value_head, dve_num_heads=2)
        .debugging(seed=0)
    )


def learner_and_episodes(config):
    """A learner and episodes sampled with its weights: chunks that end, truncate and continue."""
    # Registered here, not at import: a ray.shutdown() in an earlier test empties Tune's registry.
    register_env("short_cartpole", _short_cartpole)
    runner = SingleAgentEnvRunner(config=config)
    learner = config.build_learner(env=runner.env)
    runner.set_state({"rl_module": learner.module.get_state(inference_only=True)})
    wanted, episodes = {(True, False), (False, True), (False, False)}, []
    for _ in range(20):
        episodes += runner.sample(num_timesteps=60, random_actions=False)
        if wanted <= {(e.is_terminated, e.is_truncated) for e in episodes}:
            break
    assert wanted <= {(e.is_terminated, e.is_truncated) for e in episodes}
    return learner, episodes


def _batches(config):
    learner, episodes = learner_and_episodes(config)
    ours_pipeline = learner_connector(learner)
    rllib_pipeline = copy.deepcopy(ours_pipeline)
    ours_name = "GAEFromRolloutValues" if config.values_from_rollout else "GAEWithValuePredictions"
    assert ours_name in [type(piece).__name__ for piece in ours_pipeline.connectors]
    rllib_pipeline.remove(ours_name)
    rllib_pipeline.append(GeneralAdvantageEstimation(gamma=config.gamma, lambda_=config.lambda_))
    out = []
    for pipeline in (ours_pipeline, rllib_pipeline):
        batch = pipeline(
            rl_module=learner.module,
            batch={},
            episodes=copy.deepcopy(episodes),
            shared_data={},
            metrics=learner.metrics,
        )
        out.append(batch[MODULE])
    return learner, out


@pytest.mark.parametrize("values_from_rollout", [True, False], ids=["rollout", "value_pass"])
@pytest.mark.parametrize("use_lstm", [True, False])
@pytest.mark.parametrize("value_head", ["scalar", "dve"])
def test_advantages_and_targets_equal_rllibs_gae_and_v_old_is_kept(
    use_lstm, value_head, values_from_rollout
):
    learner, (ours, rllib) = _batches(_config(use_lstm, value_head, values_from_rollout))
    for key in (Columns.ADVANTAGES, Columns.VALUE_TARGETS, Columns.LOSS_MASK):
        torch.testing.assert_close(ours[key], rllib[key])
    # The env runners' values reach the batch (and RLlib's pipeline copies
    # them from the episodes) only when the rollout computed them.
    assert (Columns.VF_PREDS in rllib) == values_from_rollout
    with torch.no_grad():
        values = learner.module[MODULE].compute_values(ours)
    mask = ours[Columns.LOSS_MASK].bool()
    torch.testing.assert_close(ours[Columns.VF_PREDS][mask], values[mask])


def test_rollout_values_come_from_the_env_runner_and_are_required():
    config = _config(use_lstm=True, value_head="dve")
    register_env("short_cartpole", _short_cartpole)
    runner = SingleAgentEnvRunner(config=config)
    # The env runners' module keeps the critic and returns V(s_t) while sampling.
    assert runner.module.get_non_inference_attributes() == []
    episodes = runner.sample(num_timesteps=30, random_actions=False)
    for episode in episodes:
        values = episode.get_extra_model_outputs(key=Columns.VF_PREDS)
        assert len(values) == len(episode) and np.isfinite(values).all()
    # Episodes sampled without the values: a clear error, not a silent value pass.
    plain = SingleAgentEnvRunner(config=_config(True, "dve", values_from_rollout=False))
    assert Columns.VF_PREDS not in plain.sample(num_timesteps=6)[0].extra_model_outputs
    learner = config.build_learner(env=runner.env)
    with pytest.raises(ValueError, match="model_config.'values_from_rollout'.=True"):
        learner_connector(learner)(
            rl_module=learner.module,
            batch={},
            episodes=plain.sample(num_timesteps=6),
            shared_data={},
            metrics=learner.metrics,
        )
