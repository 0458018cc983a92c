"""EnvRunnerWatchdog: fails a run whose remote env runners sample nothing for too long.

An RLlib callback, installed by the DVE configs in front of the user's
callbacks; why it is needed and its bounds: docs/scaling.md, "Env runners
that never come back".
"""

from __future__ import annotations

import math
import time

from ray.rllib.callbacks.callbacks import RLlibCallback
from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED

from dve_rllib.algorithms.env_probe import env_creation_error

#: Seconds, and iterations, without a sampled step before the watchdog looks at the runners.
NO_ENV_RUNNER_LIMIT_S = 60.0
NO_ENV_RUNNER_MIN_ITERATIONS = 3


class NoEnvRunnerError(RuntimeError):
    """The env runners failed and sampled nothing for NO_ENV_RUNNER_LIMIT_S seconds."""


class EnvRunnerWatchdog(RLlibCallback):
    """Raises NoEnvRunnerError when the remote env runners have sampled nothing for too long.

    Only where there are remote env runners. After NO_ENV_RUNNER_LIMIT_S
    seconds (and NO_ENV_RUNNER_MIN_ITERATIONS iterations) without a sampled
    step, one env is created and reset as the runners' first sample does
    (``env_probe.py``): if that raises, or a runner is unhealthy or was
    restarted, the trial fails with the env's error; otherwise the runners
    are slow, not dead, and the clock starts again. The clock starts when
    the algorithm is built and at every iteration that sampled.
    """

    def __init__(self) -> None:
        super().__init__()
        self._seen_at = time.monotonic()  # since when no remote env runner has sampled
        self._iterations = 0
        self._restarts = 0

    def on_algorithm_init(self, *, algorithm, **kwargs) -> None:
        super().on_algorithm_init(algorithm=algorithm, **kwargs)
        self._seen_at = time.monotonic()

    def on_train_result(self, *, algorithm, result: dict, **kwargs) -> None:
        super().on_train_result(algorithm=algorithm, result=result, **kwargs)
        # An asynchronous algorithm (IMPALA) may report an iteration in which no
        # sample arrived: RLlib reports NaN steps then.
        env_steps = result.get(ENV_RUNNER_RESULTS, {}).get(NUM_ENV_STEPS_SAMPLED, 0)
        self.check(algorithm, int(env_steps) if math.isfinite(env_steps) else 0)

    def check(self, algorithm, env_steps: int) -> None:
        """Raises NoEnvRunnerError if the runners are dead; ``env_steps``: this iteration's."""
        group = algorithm.env_runner_group
        if group is None or group.num_remote_env_runners() == 0:
            return
        now = time.monotonic()
        if env_steps > 0:
            self._seen_at, self._iterations = now, 0
            self._restarts = group.num_remote_worker_restarts()
            return
        self._iterations += 1
        waited = now - self._seen_at
        if waited < NO_ENV_RUNNER_LIMIT_S or self._iterations < NO_ENV_RUNNER_MIN_ITERATIONS:
            return
        restarts = group.num_remote_worker_restarts()
        failing = restarts > self._restarts or (
            group.num_healthy_remote_env_runners() < group.num_remote_env_runners()
        )
        config = algorithm.config
        cause = env_creation_error(config.env, dict(config.env_config or {}))
        if cause is None and not failing:
            # Healthy runners and an env that works: slow, not dead; look again later.
            self._seen_at, self._iterations = now, 0
            return
        raise NoEnvRunnerError(
            f"no env runner of {group.num_remote_env_runners()} has sampled a step in "
            f"{waited:.0f} s ({self._iterations} iterations, "
            f"{group.num_healthy_remote_env_runners()} healthy, {restarts} restarts)"
            + (
                f"; creating and resetting the env with this trial's env_config raises {cause}"
                if cause
                else "; creating and resetting one env again worked: see the env runners' logs"
            )
        )
