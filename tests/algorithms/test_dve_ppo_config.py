"""DVEPPOConfig and PPO2Config: the setters, validation, what reaches the RLModule; registration."""

import pytest

from dve_rllib import DVEPPO, DVEPPOConfig, PPO2Config
from dve_rllib.algorithms.dve_learners import DVEPPOTorchLearner
from dve_rllib.algorithms.ppo2_learner import PPO2TorchLearner
from dve_rllib.models.actor_critic import ActorCriticRLModule
from dve_rllib.options import DVE_DEFAULTS, PPO2_DEFAULTS


def test_dve_builder_sets_the_dve_fields_and_the_model_config():
    config = DVEPPOConfig().dve(
        dve_num_heads=4, dve_mu_input="cnn", dve_k1=0.3, dve_k2=2.0, dve_cc_schedule="plateau"
    )
    assert (config.dve_num_heads, config.dve_k1, config.dve_k2) == (4, 0.3, 2.0)
    assert config.dve_cc_schedule == "plateau"
    model_config = config.model_config
    assert model_config["dve_value_head"] == "dve"
    assert model_config["dve_num_heads"] == 4
    assert model_config["dve_mu_input"] == "cnn"
    assert model_config["values_from_rollout"] is True
    # Untouched options keep their defaults.
    assert DVEPPOConfig().dve(dve_k1=0.5).dve_num_heads == 3


def test_every_option_has_one_name_setter_attribute_and_default():
    config = DVEPPOConfig()
    for name, default in {**DVE_DEFAULTS, **PPO2_DEFAULTS}.items():
        assert getattr(config, name) == default, name
    setter_args = DVEPPOConfig.dve.__code__.co_varnames
    assert set(DVE_DEFAULTS) <= set(setter_args)
    assert set(PPO2_DEFAULTS) <= set(PPO2Config.training.__code__.co_varnames)


def test_an_unknown_dve_argument_is_refused():
    with pytest.raises(TypeError, match="unexpected keyword argument 'nope'"):
        DVEPPOConfig().dve(nope=1)


def test_defaults_use_the_project_module_and_learner():
    config = DVEPPOConfig()
    assert config.get_default_rl_module_spec().module_class is ActorCriticRLModule
    assert config.get_default_learner_class() is DVEPPOTorchLearner
    assert config.algo_class is DVEPPO
    assert isinstance(DVEPPO.get_default_config(), DVEPPOConfig)


def test_ppo2_config_is_rllibs_ppo_with_the_ppo2_learner_and_no_dve():
    from ray.rllib.algorithms.ppo import PPO

    config = PPO2Config()
    assert config.algo_class is PPO
    assert config.get_default_learner_class() is PPO2TorchLearner
    assert config.get_default_rl_module_spec().module_class is ActorCriticRLModule
    assert not hasattr(config, "dve_num_heads")
    assert not any(key.startswith("dve_") for key in config.model_config)
    assert not issubclass(PPO2TorchLearner, DVEPPOTorchLearner)
    assert issubclass(DVEPPOTorchLearner, PPO2TorchLearner)
    config.environment("CartPole-v1").training(value_clipping="rllib").validate()


def test_dveppo_is_registered_with_tune_by_register():
    from ray.tune.registry import get_trainable_cls

    import dve_rllib

    dve_rllib.register()
    dve_rllib.register()
    assert get_trainable_cls("DVEPPO") is DVEPPO
    # Again for every later Ray job of this driver (Tune's registry is per job), once.
    from ray._private import worker

    assert worker._post_init_hooks.count(dve_rllib._register_names_for_this_job) == 1
    assert worker._post_init_hooks.index(dve_rllib._register_names_for_this_job) == 0


@pytest.mark.parametrize(
    "options, message",
    [
        ({"dve_num_heads": 0}, "dve_num_heads"),
        ({"dve_num_heads": 2.5}, "dve_num_heads"),
        ({"dve_k1": -0.1}, "dve_k1"),
        ({"dve_k2": -1.0}, "dve_k2"),
        ({"dve_k1": float("nan")}, "dve_k1"),
        ({"dve_cc_schedule": "sometimes"}, "dve_cc_schedule"),
        ({"dve_value_head": "gmm"}, "dve_value_head"),
        ({"dve_mu_input": "state"}, "dve_mu_input"),
        ({"dve_cc_after_env_steps": -5, "dve_cc_schedule": "after"}, "dve_cc_after_env_steps"),
        ({"dve_plateau_patience": 0, "dve_cc_schedule": "plateau"}, "patience"),
        ({"dve_value_head": "scalar", "dve_cc_schedule": "always"}, "needs dve_value_head='dve'"),
    ],
)
def test_invalid_dve_options_raise_value_error_naming_the_option(options, message):
    config = DVEPPOConfig().environment("CartPole-v1").dve(**options)
    with pytest.raises(ValueError, match=message):
        config.validate()


def test_dve_keys_in_model_config_are_refused():
    # A value other than the option's is refused, the same one is not.
    config = DVEPPOConfig().environment("CartPole-v1").rl_module(model_config={"dve_num_heads": 5})
    with pytest.raises(ValueError, match=r"dve_num_heads.*\.dve\(dve_num_heads=\.\.\.\)"):
        config.validate()
    config.dve(dve_num_heads=5).validate()


def test_valid_config_passes_validation():
    config = DVEPPOConfig().environment("CartPole-v1").dve(dve_num_heads=1, dve_cc_schedule="off")
    config.validate()
    assert config.model_config["dve_num_heads"] == 1  # the option reaches the module's config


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
