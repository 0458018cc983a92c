"""GAEWithValuePredictions: RLlib's advantages and targets, plus V_old, on real sampled episodes."""

import copy

import gymnasium as gym
import pytest
import torch
from ray.rllib.connectors.learner.general_advantage_estimation import (
    GeneralAdvantageEstimation,
)
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
from ray.tune.registry import register_env

from dve_rllib import DVEPPOConfig

MODULE = "default_policy"


def _short_cartpole(config):
    # Short time limit: the sample has terminated, truncated and continuing chunks.
    return gym.make("CartPole-v1", max_episode_steps=25)


def _config(use_lstm: bool, value_head: str) -> DVEPPOConfig:
    return (
        DVEPPOConfig()
        .environment("short_cartpole")
        .env_runners(num_env_runners=0, num_envs_per_env_runner=3, rollout_fragment_length=20)
        .training(train_batch_size_per_learner=60, minibatch_size=30, num_epochs=1)
        .rl_module(
            model_config={
                "encoder": "mlp",
                "mlp_hiddens": (8,),
                "use_lstm": use_lstm,
                "lstm_cell_size": 8,
                "max_seq_len": 7,
            }
        )
        .dve(value_head=value_head, num_heads=2)
        .debugging(seed=0)
    )


def _batches(config):
    # Registered here, not at import: a ray.shutdown() in an earlier test empties Tune's registry.
    register_env("short_cartpole", _short_cartpole)
    runner = SingleAgentEnvRunner(config=config)
    learner = config.build_learner(env=runner.env)
    runner.set_state({"rl_module": learner.module.get_state(inference_only=True)})
    # Sample until there are terminated, truncated and continuing chunks.
    wanted, episodes = {(True, False), (False, True), (False, False)}, []
    for _ in range(20):
        episodes += runner.sample(num_timesteps=60, random_actions=False)
        if wanted <= {(e.is_terminated, e.is_truncated) for e in episodes}:
            break
    assert wanted <= {(e.is_terminated, e.is_truncated) for e in episodes}
    ours_pipeline = learner._learner_connector
    rllib_pipeline = copy.deepcopy(ours_pipeline)
    rllib_pipeline.remove("GAEWithValuePredictions")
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


@pytest.mark.parametrize("use_lstm", [True, False])
@pytest.mark.parametrize("value_head", ["scalar", "dve"])
def test_advantages_and_targets_equal_rllibs_gae_and_v_old_is_kept(use_lstm, value_head):
    learner, (ours, rllib) = _batches(_config(use_lstm, value_head))
    for key in (Columns.ADVANTAGES, Columns.VALUE_TARGETS, Columns.LOSS_MASK):
        torch.testing.assert_close(ours[key], rllib[key])
    assert Columns.VF_PREDS not in rllib
    with torch.no_grad():
        values = learner.module[MODULE].compute_values(ours)
    mask = ours[Columns.LOSS_MASK].bool()
    torch.testing.assert_close(ours[Columns.VF_PREDS][mask], values[mask])
