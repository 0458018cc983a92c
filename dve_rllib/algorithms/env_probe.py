"""Creating one env as RLlib's env runners do, to learn the error they only logged.

Run as a Ray task where the env runners ran; used while training
(``EnvRunnerWatchdog``) and in ``rllib train``'s report of a failed trial.
Ray is imported inside the functions (``tests/test_imports.py``).
"""

from __future__ import annotations

from typing import Any

#: Seconds the probe may take (an AI2-THOR env starts Unity); past it, no answer.
ENV_PROBE_TIMEOUT_S = 120.0


def env_creation_error(env: object, env_config: dict[str, Any]) -> str | None:
    """What creating and resetting one env raises, as 'ValueError: first line', or None.

    The env is created as a Ray task (0 CPUs, no retries) with `env_config`
    as an env runner's ``EnvContext`` and reset as its first sample does.
    None where that works, where `env` is a class (not a registered name),
    or where the probe runs past ENV_PROBE_TIMEOUT_S. Needs Ray initialised.
    """
    import ray

    if not isinstance(env, str):
        return None
    task = ray.remote(num_cpus=0, max_retries=0)(_create_and_reset).remote(env, dict(env_config))
    try:
        return ray.get(task, timeout=ENV_PROBE_TIMEOUT_S)
    except ray.exceptions.GetTimeoutError:
        ray.cancel(task, force=True)
        return None
    except ray.exceptions.RayError as err:  # the probe's worker died (the env crashed it)
        return _first_line(err)


def _create_and_reset(env: str, env_config: dict[str, Any]) -> str | None:
    """Runs in the Ray task: the env's own error, or None."""
    import gymnasium as gym
    from ray.rllib.env.env_context import EnvContext

    from dve_rllib.rllib_private import tune_env_creator

    try:
        creator = tune_env_creator(env)
        context = EnvContext(env_config, worker_index=1, num_workers=1)
        instance = creator(context) if creator is not None else gym.make(env, **env_config)
        try:
            instance.reset(seed=0)
        finally:
            instance.close()
    except Exception as err:  # noqa: BLE001 (whatever the env raises is the answer)
        return _first_line(err)
    return None


def _first_line(err: BaseException) -> str:
    lines = str(err).strip().splitlines()
    return f"{type(err).__name__}: {lines[0]}" if lines else type(err).__name__
