"""The env runners' inference-only copy of ActorCriticRLModule, for both encoders.

The copy leaves the critic out (RLlib syncs only the actor's weights to env
runners) and, given the learner's inference-only state, acts exactly as the
learner's module does: same logits, same recurrent state out.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from ray.rllib.core.columns import Columns

from dve_rllib.models.spec import ActorCriticRLModuleSpec


def frames(rng, batch_size):
    """A batch of one step of 64x64 RGB frames: the IMPALA CNN encoder's input."""
    return torch.from_numpy(rng.integers(0, 256, (batch_size, 1, 64, 64, 3), dtype=np.uint8))


def navigation_features(rng, batch_size):
    """One step of SAVN's inputs: ResNet features, the target's GloVe vector, the last action."""
    previous = np.zeros((batch_size, 1, 7), np.float32)
    previous[..., 6] = 1.0
    return {
        "visual": torch.from_numpy(rng.random((batch_size, 1, 512, 7, 7), dtype=np.float32)),
        "target": torch.from_numpy(rng.standard_normal((batch_size, 1, 300), np.float32)),
        "previous_action": torch.from_numpy(previous),
    }


ENCODERS = {
    "impala_cnn": (
        gym.spaces.Box(0, 255, (64, 64, 3), np.uint8),
        gym.spaces.Discrete(15),
        {"cnn_channels": (4, 8, 8), "cnn_out_dim": 32, "lstm_cell_size": 16},
        frames,
    ),
    "navigation": (
        gym.spaces.Dict(
            {
                "visual": gym.spaces.Box(-np.inf, np.inf, (512, 7, 7), np.float32),
                "target": gym.spaces.Box(-np.inf, np.inf, (300,), np.float32),
                "previous_action": gym.spaces.Box(0.0, 1.0, (7,), np.float32),
            }
        ),
        gym.spaces.Discrete(6),
        {"lstm_cell_size": 32, "cnn_channels": (4, 8, 8)},
        navigation_features,
    ),
}


@pytest.mark.parametrize("encoder", sorted(ENCODERS))
def test_inference_only_copy_has_no_critic_and_loads_learner_weights(encoder):
    obs_space, action_space, model_config, make_obs = ENCODERS[encoder]

    def make_module(inference_only):
        torch.manual_seed(0)
        return ActorCriticRLModuleSpec(
            observation_space=obs_space,
            action_space=action_space,
            inference_only=inference_only,
            model_config={**model_config, "dve_value_head": "dve"},
        ).build()

    learner_module = make_module(inference_only=False)
    runner_module = make_module(inference_only=True)
    assert not hasattr(runner_module, "_value_head")
    state = learner_module.get_state(inference_only=True)
    assert not any(key.startswith("_value_head") for key in state)
    runner_module.set_state(state)

    initial = learner_module.get_initial_state()
    batch = {
        Columns.OBS: make_obs(np.random.default_rng(0), 2),
        Columns.STATE_IN: {
            k: torch.from_numpy(v).unsqueeze(0).repeat(2, 1) for k, v in initial.items()
        },
    }
    learner_out = learner_module.forward_exploration(batch)
    runner_out = runner_module.forward_exploration(batch)
    torch.testing.assert_close(
        runner_out[Columns.ACTION_DIST_INPUTS], learner_out[Columns.ACTION_DIST_INPUTS]
    )
    # The recurrent state the env runner carries to its next step (the LSTM's,
    # and the navigation model's previous action probabilities).
    assert runner_out[Columns.STATE_OUT].keys() == learner_out[Columns.STATE_OUT].keys()
    for key in learner_out[Columns.STATE_OUT]:
        torch.testing.assert_close(
            runner_out[Columns.STATE_OUT][key], learner_out[Columns.STATE_OUT][key]
        )
