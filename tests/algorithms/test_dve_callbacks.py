"""The DVE callbacks: installed in front of the user's, the env-runner watchdog, the efficiency."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
from ray.rllib.callbacks.callbacks import RLlibCallback

from dve_rllib import DVEIMPALAConfig, DVEPPOConfig
from dve_rllib.algorithms import env_runner_watchdog
from dve_rllib.algorithms.dve_config import DVECallbacks
from dve_rllib.algorithms.efficiency_metrics import NavigationEfficiencyMetrics
from dve_rllib.algorithms.env_runner_watchdog import EnvRunnerWatchdog, NoEnvRunnerError


class UserCallback(RLlibCallback):
    pass


@pytest.mark.parametrize("config_class", [DVEPPOConfig, DVEIMPALAConfig])
def test_the_dve_callbacks_run_before_the_users(config_class):
    assert config_class().callbacks_class is DVECallbacks
    assert issubclass(DVECallbacks, EnvRunnerWatchdog)
    assert issubclass(DVECallbacks, NavigationEfficiencyMetrics)
    config = config_class().callbacks(UserCallback)
    assert config.callbacks_class == [DVECallbacks, UserCallback]
    # Through a config dict (YAML, Tune), and twice: each class once.
    again = config_class().update_from_dict(config.to_dict()).callbacks([UserCallback])
    assert again.callbacks_class == [DVECallbacks, UserCallback]
    assert config_class().callbacks(None).callbacks_class is DVECallbacks


class Group:
    """The EnvRunnerGroup calls the watchdog makes."""

    def __init__(self, remote=1, healthy=1, restarts=0):
        self.remote, self.healthy, self.restarts = remote, healthy, restarts

    def num_remote_env_runners(self):
        return self.remote

    def num_healthy_remote_env_runners(self):
        return self.healthy

    def num_remote_worker_restarts(self):
        return self.restarts


def _algorithm(group):
    return SimpleNamespace(
        env_runner_group=group, config=SimpleNamespace(env="navigation", env_config={})
    )


def _iterate(watchdog, algorithm, steps):
    watchdog.on_train_result(
        algorithm=algorithm, result={"env_runners": {"num_env_steps_sampled": steps}}
    )


def test_the_watchdog_fails_a_run_whose_runners_sample_nothing(monkeypatch):
    monkeypatch.setattr(env_runner_watchdog, "NO_ENV_RUNNER_LIMIT_S", 0.0)
    probes = []
    monkeypatch.setattr(
        env_runner_watchdog,
        "env_creation_error",
        lambda env, env_config: probes.append(env) or "ValueError: no scene",
    )
    watchdog, algorithm = EnvRunnerWatchdog(), _algorithm(Group())
    for _ in range(env_runner_watchdog.NO_ENV_RUNNER_MIN_ITERATIONS - 1):
        _iterate(watchdog, algorithm, float("nan"))  # IMPALA without a sample: NaN
    assert probes == []
    with pytest.raises(NoEnvRunnerError) as caught:
        _iterate(watchdog, algorithm, 0)
    assert probes == ["navigation"]
    message = str(caught.value)
    assert message.startswith("no env runner of 1 has sampled a step in "), message
    assert message.endswith(
        "(3 iterations, 1 healthy, 0 restarts); creating and resetting the env with "
        "this trial's env_config raises ValueError: no scene"
    ), message


def test_the_watchdog_restarts_its_clock_on_samples_and_on_slow_healthy_runners(monkeypatch):
    monkeypatch.setattr(env_runner_watchdog, "NO_ENV_RUNNER_LIMIT_S", 0.0)
    monkeypatch.setattr(env_runner_watchdog, "env_creation_error", lambda env, env_config: None)
    watchdog, algorithm = EnvRunnerWatchdog(), _algorithm(Group())
    for steps in (0, 0, 5, 0, 0, 0):  # the env works and the runners are healthy
        _iterate(watchdog, algorithm, steps)
    algorithm.env_runner_group.restarts = 1  # a runner was restarted: failing
    for _ in range(2):
        _iterate(watchdog, algorithm, 0)
    with pytest.raises(NoEnvRunnerError, match="again worked: see the env runners' logs"):
        _iterate(watchdog, algorithm, 0)
    # Without remote env runners there is nothing to watch.
    local = EnvRunnerWatchdog()
    for _ in range(10):
        _iterate(local, _algorithm(Group(remote=0, healthy=0)), 0)


def test_the_dve_callbacks_run_both_and_the_efficiency_first(monkeypatch):
    monkeypatch.setattr(env_runner_watchdog, "NO_ENV_RUNNER_LIMIT_S", 0.0)
    monkeypatch.setattr(env_runner_watchdog, "NO_ENV_RUNNER_MIN_ITERATIONS", 1)
    monkeypatch.setattr(env_runner_watchdog, "env_creation_error", lambda env, config: "E: x")
    result = {"env_runners": {"episode_return_mean": 1.0, "episode_len_mean": 4.0}}
    with pytest.raises(NoEnvRunnerError):
        DVECallbacks().on_train_result(algorithm=_algorithm(Group()), result=result)
    assert result["dve"] == {"train_navigation_efficiency_x1e-2": 25.0}


def test_navigation_efficiency_is_added_under_dve():
    result = {
        "dve": {"cc_active": 0.0},
        "env_runners": {"episode_return_mean": 3.0, "episode_len_mean": 60.0},
        "evaluation": {"env_runners": {"episode_return_mean": 1.0, "episode_len_mean": 50.0}},
    }
    NavigationEfficiencyMetrics().on_train_result(algorithm=None, result=result)
    assert list(result["dve"]) == [
        "cc_active",
        "train_navigation_efficiency_x1e-2",
        "evaluation_navigation_efficiency_x1e-2",
    ]
    assert result["dve"]["train_navigation_efficiency_x1e-2"] == pytest.approx(5.0)
    assert result["dve"]["evaluation_navigation_efficiency_x1e-2"] == pytest.approx(2.0)
