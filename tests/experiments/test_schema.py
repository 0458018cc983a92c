"""Config keys and value types: a hand-made schema, and the one read off PPOConfig.

The tests named `*ppo*` import RLlib (starting nothing), since the schema read
off PPOConfig depends on the installed RLlib.
"""

from __future__ import annotations

import pytest

from dve_rllib.experiments import schema
from dve_rllib.experiments.schema import ConfigSchema, Setting
from tests.experiments.specs import error_of

# --------------------------------------------------------------------------
# Config keys and types (with a hand-made schema)
# --------------------------------------------------------------------------

S = Setting
SCHEMA = ConfigSchema.from_table(
    "Algo",
    {
        "lr": S("lr", 5e-5),
        "num_env_runners": S("num_env_runners", 0),
        "explore": S("explore", True),
        "framework": S("framework_str", "torch"),
        "framework_str": S("framework_str", "torch"),
        "rollout_fragment_length": S("rollout_fragment_length", "auto"),
        "env_config": S("env_config", {}),
        "model_config": S("model_config", {}),
        "evaluation_config": S("evaluation_config", None),
        "evaluation_interval": S("evaluation_interval", None),
        "seed": S("seed", None),
        "lambda": S("lambda_", 1.0),
        "lambda_": S("lambda_", 1.0),
        "num_rollout_workers": S(
            "num_rollout_workers", problem="cannot be set: use num_env_runners"
        ),
        "sgd_minibatch_size": S("sgd_minibatch_size", problem=schema.RETIRED),
    },
)


def test_check_config_keys_accepts_valid_config() -> None:
    schema.check_config_keys(
        {
            "lr": 1,
            "num_env_runners": {"grid_search": [0, 1]},
            "explore": False,
            "framework": "torch",
            "lambda": 0.95,
            "rollout_fragment_length": 200,
            "env_config": {"anything": object()},
            "model_config": {"fcnet_hiddens": [32]},
            "evaluation_config": {"explore": False},
            "evaluation_interval": 1,
            "seed": [1, 2],
        },
        SCHEMA,
        "w",
    )
    assert "unknown config key 'lrr'" in error_of(schema.check_config_keys, {"lrr": 1}, SCHEMA, "w")


@pytest.mark.parametrize(
    ("config", "expected"),
    [
        ({"lrr": 0.1}, "w: unknown config key 'lrr' for Algo; did you mean 'lr'?"),
        ({"num_env_runner": 1}, "did you mean 'num_env_runners'?"),
        ({"num_rollout_worker": 1}, "unknown config key 'num_rollout_worker' for Algo (valid"),
        (
            {"sgd_minibatch_size": 64},
            "config key 'sgd_minibatch_size' is deprecated in this RLlib: its value would be "
            "ignored",
        ),
        ({"frameworks": "torch"}, "did you mean 'framework' or 'framework_str'?"),
        ({"evaluation_num_episodes": 5}, "unknown config key 'evaluation_num_episodes'"),
        ({"num_env_runners": "x"}, "'num_env_runners' has value 'x' (a string); must be a number"),
        ({"num_env_runners": {"choice": [1, "two"]}}, "has value 'two' (a string)"),
        ({"explore": "yes"}, "'explore' has value 'yes' (a string); must be true or false"),
        ({"framework": 3.5j}, "must be a string (default: 'torch')"),
        ({"env_config": [1]}, "'env_config' has value [1] (a list); must be a mapping"),
        ({"model_config": 32}, "'model_config' has value 32 (a number); must be a mapping"),
        ({"evaluation_config": {"explor": False}}, "w: evaluation_config: unknown config key"),
    ],
)
def test_check_config_keys_errors(config: dict, expected: str) -> None:
    assert expected in error_of(schema.check_config_keys, config, SCHEMA, "w")


def test_numbers_accept_schedules_and_auto() -> None:
    schema.check_config_keys(
        {"lr": [[0, 1e-3], [1000, 1e-4]], "num_env_runners": "auto"}, SCHEMA, "w"
    )
    assert "must be a number" in error_of(schema.check_config_keys, {"lr": "fast"}, SCHEMA, "w")


def test_floats_where_floats() -> None:
    converted = schema.floats_where_floats(
        {
            "lr": 1,
            "lambda": {"grid_search": [1, 0.9]},
            "num_env_runners": 2,
            "evaluation_config": {"lr": 0},
            "env_config": {"x": 1},
        },
        SCHEMA,
    )
    assert converted == {
        "lr": 1.0,
        "lambda": {"grid_search": [1.0, 0.9]},
        "num_env_runners": 2,
        "evaluation_config": {"lr": 0.0},
        "env_config": {"x": 1},
    }
    assert isinstance(converted["lr"], float) and isinstance(converted["num_env_runners"], int)


@pytest.fixture(scope="module")
def ppo_schema() -> ConfigSchema:
    from ray.rllib.algorithms.ppo import PPO

    return ConfigSchema.for_algorithm(PPO)


def test_ppo_schema_reads_update_from_dict_rules(ppo_schema: ConfigSchema) -> None:
    canonical = ppo_schema.canonical
    for key in [
        "model_config",
        "env_config",
        "num_env_runners",
        "num_envs_per_env_runner",
        "train_batch_size_per_learner",
        "minibatch_size",
        "num_epochs",
        "lr",
        "gamma",
        "evaluation_config",
        "evaluation_interval",
        "entropy_coeff",
    ]:
        assert canonical(key) == key
    assert canonical("lambda") == "lambda_"
    assert canonical("num_workers") == "num_env_runners"
    assert canonical("framework") == "framework_str"
    # Methods are attributes too, but no config key:
    assert canonical("training") is None and canonical("validate") is None
    # In vars() but not an evaluation() argument: update_from_dict raises TypeError.
    assert canonical("evaluation_num_episodes") is None
    # A renamed setting whose setter raises, and a retired one RLlib would ignore:
    renamed = ppo_schema.setting("num_rollout_workers").problem
    assert "Use `AlgorithmConfig.num_env_runners`" in renamed
    assert ppo_schema.setting("sgd_minibatch_size").problem == schema.RETIRED
    assert ppo_schema.suggestions("minibatch_sise")[0] == "minibatch_size"
    assert "sgd_minibatch_size" not in ppo_schema.suggestions("minibatch_sise")
    # A property (its value stored as _train_batch_size_per_learner):
    assert ppo_schema.setting("train_batch_size_per_learner").default == 4000
    assert "train_batch_size_per_learner" in ppo_schema.suggestions("train_batch_size_per_lerner")
    # Keys whose update_from_dict setter refuses a placeholder are still known:
    assert ppo_schema.canonical("env_config") == "env_config"
    assert ppo_schema.canonical("callbacks") == "callbacks"


@pytest.mark.parametrize(
    ("config", "expected"),
    [
        ({"minibatch_sze": 64}, "unknown config key 'minibatch_sze' for PPO; did you mean"),
        ({"sgd_minibatch_size": 64}, "'sgd_minibatch_size' is deprecated in this RLlib: its"),
        ({"num_rollout_workers": 2}, "Use `AlgorithmConfig.num_env_runners` instead"),
    ],
)
def test_ppo_key_errors(ppo_schema: ConfigSchema, config: dict, expected: str) -> None:
    assert expected in error_of(schema.check_config_keys, config, ppo_schema, "w")
