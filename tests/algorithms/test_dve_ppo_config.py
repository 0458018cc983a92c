"""DVEPPOConfig: the .dve() builder, validation, what reaches the RLModule; registration."""

import pytest

from dve_rllib import DVEPPO, DVEPPOConfig
from dve_rllib.algorithms.learner import DVEPPOTorchLearner
from dve_rllib.models.rl_module import ActorCriticRLModule


def test_dve_builder_sets_the_dve_fields_and_the_model_config():
    config = DVEPPOConfig().dve(num_heads=4, mu_input="cnn", k1=0.3, k2=2.0, cc_schedule="plateau")
    assert (config.dve_num_heads, config.dve_k1, config.dve_k2) == (4, 0.3, 2.0)
    assert config.dve_cc_schedule == "plateau"
    model_config = config.model_config
    assert model_config["value_head"] == "dve"
    assert model_config["num_value_heads"] == 4
    assert model_config["mu_input"] == "cnn"
    # Untouched options keep their defaults.
    assert DVEPPOConfig().dve(k1=0.5).dve_num_heads == 3


def test_defaults_use_the_project_module_and_learner():
    config = DVEPPOConfig()
    assert config.get_default_rl_module_spec().module_class is ActorCriticRLModule
    assert config.get_default_learner_class() is DVEPPOTorchLearner
    assert config.algo_class is DVEPPO
    assert isinstance(DVEPPO.get_default_config(), DVEPPOConfig)


def test_dveppo_is_registered_with_tune_when_the_algorithms_are_imported():
    from ray.tune.registry import get_trainable_cls

    assert get_trainable_cls("DVEPPO") is DVEPPO


@pytest.mark.parametrize(
    "options, message",
    [
        ({"num_heads": 0}, "dve_num_heads"),
        ({"num_heads": 2.5}, "dve_num_heads"),
        ({"k1": -0.1}, "dve_k1"),
        ({"k2": -1.0}, "dve_k2"),
        ({"k1": float("nan")}, "dve_k1"),
        ({"cc_schedule": "sometimes"}, "dve_cc_schedule"),
        ({"value_head": "gmm"}, "dve_value_head"),
        ({"mu_input": "state"}, "dve_mu_input"),
        ({"cc_after_env_steps": -5, "cc_schedule": "after"}, "dve_cc_after_env_steps"),
        ({"plateau_patience": 0, "cc_schedule": "plateau"}, "patience"),
        ({"value_head": "scalar", "cc_schedule": "always"}, "needs dve_value_head='dve'"),
    ],
)
def test_invalid_dve_options_raise_value_error_naming_the_option(options, message):
    config = DVEPPOConfig().environment("CartPole-v1").dve(**options)
    with pytest.raises(ValueError, match=message):
        config.validate()


def test_dve_keys_in_model_config_are_refused():
    config = (
        DVEPPOConfig().environment("CartPole-v1").rl_module(model_config={"num_value_heads": 5})
    )
    with pytest.raises(ValueError, match="num_value_heads.*dve_num_heads"):
        config.validate()
    config = (
        DVEPPOConfig()
        .environment("CartPole-v1")
        .rl_module(model_config={"values_in_rollout": False})
    )
    with pytest.raises(ValueError, match="values_in_rollout.*values_from_rollout"):
        config.validate()


def test_valid_config_passes_validation():
    DVEPPOConfig().environment("CartPole-v1").dve(num_heads=1, cc_schedule="off").validate()


def test_ppo2_options_default_to_ppo2_and_reward_normalisation_off():
    config = DVEPPOConfig()
    assert config.value_clipping == "ppo2"
    assert config.advantage_normalization == "minibatch"
    assert config.adam_epsilon == 1e-5
    assert config.reward_normalization is False and config.reward_clip == 10.0
    config.training(value_clipping="rllib", reward_normalization=True, lr=1e-3)
    assert (config.value_clipping, config.reward_normalization, config.lr) == ("rllib", True, 1e-3)


@pytest.mark.parametrize(
    "options, message",
    [
        (
            {"value_clipping": "huber"},
            r"value_clipping = 'huber'; allowed: \['ppo2', 'rllib', 'none'\]",
        ),
        ({"advantage_normalization": "none"}, "advantage_normalization = 'none'"),
        ({"adam_epsilon": 0.0}, "adam_epsilon = 0.0; must be a finite number > 0"),
        ({"reward_clip": -1.0}, "reward_clip"),
        ({"reward_normalization": "yes"}, "reward_normalization = 'yes'; must be true or false"),
    ],
)
def test_invalid_ppo2_options_raise_value_error_naming_the_option(options, message):
    config = DVEPPOConfig().environment("CartPole-v1").training(**options)
    with pytest.raises(ValueError, match=message):
        config.validate()


def test_reward_normalisation_puts_its_piece_first_in_the_env_runner_pipeline():
    import gymnasium as gym

    env = gym.make("CartPole-v1")
    config = DVEPPOConfig().environment("CartPole-v1").training(gamma=0.97)
    assert "NormalizeRewards" not in [
        type(c).__name__ for c in config.build_env_to_module_connector(env=env)
    ]
    config.training(reward_normalization=True, reward_clip=5.0)
    first = config.build_env_to_module_connector(env=env).connectors[0]
    assert type(first).__name__ == "NormalizeRewards"
    assert (first.gamma, first.clip) == (0.97, 5.0)
