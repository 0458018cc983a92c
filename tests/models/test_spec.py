"""The default spec builds the domain's module for the env, and checkpoints name that class."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule
from ray.rllib.core.rl_module.rl_module import RLModule

from dve_rllib import DVEIMPALAConfig, DVEPPOConfig, PPO2Config
from dve_rllib.models.actor_critic import ActorCriticRLModule
from dve_rllib.models.spec import ActorCriticRLModuleSpec
from dve_rllib.navigation.module import NavigationRLModule
from dve_rllib.procgen.module import ProcGenRLModule

FRAMES = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
VECTORS = gym.spaces.Box(-1.0, 1.0, (5,), np.float32)
NAVIGATION = gym.spaces.Dict(
    {
        "visual": gym.spaces.Box(-np.inf, np.inf, (8, 7, 7), np.float32),
        "target": gym.spaces.Box(-np.inf, np.inf, (300,), np.float32),
        "previous_action": gym.spaces.Box(0.0, 1.0, (6,), np.float32),
    }
)
SMALL = {"cnn_channels": (4, 8, 8), "cnn_out_dim": 32, "lstm_cell_size": 16}


def build(obs_space, **model_config):
    return ActorCriticRLModuleSpec(
        observation_space=obs_space,
        action_space=gym.spaces.Discrete(6),
        model_config={**SMALL, **model_config},
    ).build()


@pytest.mark.parametrize(
    "obs_space, model_config, expected",
    [
        (FRAMES, {}, ProcGenRLModule),
        (VECTORS, {}, ProcGenRLModule),
        (FRAMES, {"encoder": "impala_cnn"}, ProcGenRLModule),
        (VECTORS, {"encoder": "mlp"}, ProcGenRLModule),
        (NAVIGATION, {}, NavigationRLModule),
        (NAVIGATION, {"encoder": "navigation"}, NavigationRLModule),
    ],
)
def test_the_spec_builds_the_module_of_the_encoder_and_the_space(obs_space, model_config, expected):
    module = build(obs_space, **model_config)
    assert type(module) is expected and isinstance(module, ActorCriticRLModule)


def test_a_box_encoder_on_navigation_observations_is_refused():
    with pytest.raises(ValueError, match="needs a Box observation space, got a Dict"):
        build(NAVIGATION, encoder="impala_cnn")


@pytest.mark.parametrize("config_class", [DVEPPOConfig, DVEIMPALAConfig, PPO2Config])
def test_the_configs_default_spec_names_the_base_class(config_class):
    spec = config_class().get_default_rl_module_spec()
    assert isinstance(spec, ActorCriticRLModuleSpec) and spec.module_class is ActorCriticRLModule


def test_a_subclass_named_in_the_spec_is_built_as_named():
    spec = ActorCriticRLModuleSpec(
        module_class=NavigationRLModule,
        observation_space=NAVIGATION,
        action_space=gym.spaces.Discrete(6),
        model_config=SMALL,
    )
    assert type(spec.build()) is NavigationRLModule


def test_the_base_alone_builds_no_network():
    with pytest.raises(NotImplementedError, match="ActorCriticRLModule is the base"):
        ActorCriticRLModule(
            observation_space=FRAMES, action_space=gym.spaces.Discrete(6), model_config=SMALL
        )


@pytest.mark.parametrize(
    "obs_space, expected", [(FRAMES, ProcGenRLModule), (NAVIGATION, NavigationRLModule)]
)
def test_checkpoints_record_the_built_class(tmp_path, obs_space, expected):
    module = build(obs_space)
    module.save_to_path(tmp_path / "single")
    restored = RLModule.from_checkpoint(tmp_path / "single")
    assert type(restored) is expected
    for name, value in module.state_dict().items():
        assert torch.equal(restored.state_dict()[name], value), name

    # The learners' and env runners' path: a MultiRLModule built from the spec.
    spec = ActorCriticRLModuleSpec(
        observation_space=obs_space, action_space=gym.spaces.Discrete(6), model_config=SMALL
    )
    multi = spec.as_multi_rl_module_spec().build()
    assert type(multi["default_policy"]) is expected
    multi.save_to_path(tmp_path / "multi")
    assert type(MultiRLModule.from_checkpoint(tmp_path / "multi")["default_policy"]) is expected
