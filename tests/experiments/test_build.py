"""From ExperimentSpec to PreparedExperiment against the installed RLlib (starts nothing)."""

from __future__ import annotations

from pathlib import Path

import pytest

from dve_rllib import experiments
from dve_rllib.experiments import build, search_spaces
from tests.experiments.specs import error_of, minimal, parse


def test_ppo_build_algorithm_config_keeps_search_spaces() -> None:
    from ray.rllib.algorithms.ppo import PPO
    from ray.tune.search.sample import Float

    config = search_spaces.to_tune_search_space(
        {
            "lr": {"grid_search": [1e-3, 1e-4]},
            "gamma": {"uniform": [0.9, 0.99]},
            "lambda": 0.9,
            "model_config": {"fcnet_hiddens": {"grid_search": [[16], [32]]}},
            "env_config": {"levels": {"choice": [1, 2]}},
            "evaluation_config": {"explore": False},
        }
    )
    algo_config = build.build_algorithm_config(PPO, "CartPole-v1", config)
    assert algo_config.env == "CartPole-v1"
    as_dict = algo_config.to_dict()  # what Tune resolves for each trial
    assert as_dict["lr"] == {"grid_search": [1e-3, 1e-4]}
    assert isinstance(as_dict["gamma"], Float)
    assert as_dict["lambda"] == 0.9
    assert as_dict["_model_config"] == {"fcnet_hiddens": {"grid_search": [[16], [32]]}}
    assert sorted(search_spaces.searched_keys(as_dict)) == [
        "_model_config/fcnet_hiddens",
        "env_config/levels",
        "gamma",
        "lr",
    ]
    # A trial's resolved dict goes back through update_from_dict (Algorithm.__init__):
    resolved = dict(as_dict, lr=1e-3, gamma=0.95, _model_config={"fcnet_hiddens": [16]})
    resolved["env_config"] = {"levels": 2}
    round_trip = PPO.get_default_config().update_from_dict(resolved)
    assert (round_trip.lr, round_trip.gamma, round_trip.lambda_) == (1e-3, 0.95, 0.9)
    assert round_trip.model_config["fcnet_hiddens"] == [16]
    assert round_trip.evaluation_config == {"explore": False}


def test_ppo_build_algorithm_config_names_the_failing_key() -> None:
    from ray.rllib.algorithms.ppo import PPO

    message = error_of(
        build.build_algorithm_config, PPO, "CartPole-v1", {"lr": 0.1, "num_rollout_workers": 2}
    )
    assert "config key 'num_rollout_workers'" in message and "num_env_runners" in message


def test_ppo_prepare_experiment(tmp_path: Path) -> None:
    spec = parse(
        minimal(
            storage_path=str(tmp_path / "out"),
            config={
                "num_env_runners": 0,
                "entropy_coeff": 0,
                "lr": {"grid_search": [1e-3, 1e-4]},
                "model_config": {"fcnet_hiddens": {"grid_search": [[16], [32]]}},
            },
        )
    )
    prepared = experiments.prepare(spec)
    assert prepared.algo_cls.__name__ == "PPO"
    assert prepared.searched == ["lr", "_model_config/fcnet_hiddens"]
    assert prepared.resources == {"CPU": 1.0}
    assert prepared.storage_path == str(tmp_path / "out")
    assert prepared.algo_config.entropy_coeff == 0.0
    assert (prepared.metric, prepared.mode) == ("env_runners/episode_return_mean", "max")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        (minimal(run="PPOO"), "unknown algorithm 'run: PPOO'; did you mean 'PPO'"),
        (
            minimal(env="CartPol-v1"),
            "unknown environment 'env: CartPol-v1' (gymnasium: Environment `CartPol` doesn't "
            "exist. Did you mean: `CartPole`?",
        ),
        (minimal(env="procgn"), "unknown environment 'env: procgn'; did you mean 'procgen'?"),
        (
            minimal(env="CartPole-v9"),
            "It provides versioned environments: [ `v0`, `v1` ]",
        ),
        (minimal(env="no_such_module:Env-v0"), "cannot import module 'no_such_module'"),
        (
            minimal(config={"entropy_coeff": -1}),
            "PPO rejects the config: `entropy_coeff` must be >= 0.0",
        ),
        (
            minimal(
                config={
                    "train_batch_size_per_learner": 128,
                    "minibatch_size": {"grid_search": [64, 256]},
                }
            ),
            "PPO rejects the config (with minibatch_size=256): `minibatch_size` (256) must be <=",
        ),
        (minimal(scheduler="hyperbnd"), "scheduler 'hyperbnd': unknown scheduler; did you mean"),
        (
            minimal(scheduler={"type": "asha", "grace_peroid": 1}),
            "scheduler 'asha': unknown argument 'grace_peroid'; did you mean 'grace_period'?",
        ),
        (
            minimal(scheduler={"type": "async_hyperband", "grace_period": 0}),
            "scheduler 'async_hyperband': grace_period must be positive!",
        ),
    ],
)
def test_ppo_prepare_experiment_errors(body: dict, expected: str) -> None:
    message = error_of(experiments.prepare, parse(body))
    assert message.startswith("x.yaml: experiment 'exp': ") and expected in message


def test_the_dve_names_offered_as_suggestions_are_registered() -> None:
    from ray.tune.registry import get_trainable_cls

    import dve_rllib

    dve_rllib.register()
    for env in build.DVE_ENVS:
        assert build.tune_env_creator(env) is not None, env
    for algo in build.DVE_ALGORITHMS:
        assert get_trainable_cls(algo).__name__ == algo
    assert build.tune_env_creator("CartPole-v1") is None


def test_version_less_gymnasium_id_is_accepted() -> None:
    build.check_env("CartPole", "w")
    assert error_of(build.check_env, "CartPol", "w").startswith("w: unknown environment")


def test_ppo_scheduler_is_created() -> None:
    from ray.tune.schedulers import AsyncHyperBandScheduler

    prepared = experiments.prepare(
        parse(minimal(scheduler={"type": "asha", "grace_period": 2, "max_t": 10}))
    )
    assert isinstance(prepared.scheduler, AsyncHyperBandScheduler)
    assert prepared.scheduler._max_t == 10 and prepared.scheduler._brackets[0]._rungs[-1][0] == 2
