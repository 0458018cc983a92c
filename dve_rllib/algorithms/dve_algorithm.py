"""The algorithm side of L_CC, for any RLlib algorithm: the schedule, its state, its results.

:class:`DVEAlgorithmMixin` goes in front of an RLlib ``Algorithm``
(``DVEPPO(DVEAlgorithmMixin, PPO)``, ``DVEIMPALA(DVEAlgorithmMixin,
IMPALA)``). The schedule lives here, not in the learners: it needs the env
runners' episode lengths, it is saved with the algorithm's state (also under
Tune), and it is pushed to every learner, so that all data-parallel learners
use the same switch.
"""

from __future__ import annotations

import logging
import math
import time

from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    EPISODE_LEN_MEAN,
    EPISODE_RETURN_MEAN,
    EVALUATION_RESULTS,
    NUM_ENV_STEPS_SAMPLED,
)

from dve_rllib.algorithms.env_probe import env_creation_error
from dve_rllib.episode_metrics import NAV_EFFICIENCY_DISPLAY_SCALE, navigation_efficiency

logger = logging.getLogger(__name__)

CC_STATE_KEY = "dve_cc_schedule"
RESULTS_KEY = "dve"

#: A trial with remote env runners fails once they have failed for this many
#: seconds (and at least ``NO_ENV_RUNNER_MIN_ITERATIONS`` iterations) without a
#: sampled step. RLlib restarts a failed env runner before every iteration
#: (restart_failed_env_runners, up to 1000 times), and one whose env breaks
#: every time leaves IMPALA iterating at 0 env steps forever; a
#: restart that works takes seconds, so 60 s of none is a dead run. The
#: trial then fails within that plus one iteration and the env probe's
#: timeout (dve_rllib.algorithms.env_probe.ENV_PROBE_TIMEOUT_S).
NO_ENV_RUNNER_LIMIT_S = 60.0
NO_ENV_RUNNER_MIN_ITERATIONS = 3


class NoEnvRunnerError(RuntimeError):
    """The env runners failed and sampled nothing for NO_ENV_RUNNER_LIMIT_S seconds."""


class DVEAlgorithmMixin:
    """Owns the L_CC schedule, reports it under ``result["dve"]`` and checkpoints it."""

    def setup(self, config) -> None:
        super().setup(config)
        self._cc_schedule = self.config.make_cc_schedule()
        self._push_cc_state()
        # Since when no remote env runner has been seen healthy (or sampling).
        self._env_runners_seen_at = time.monotonic()
        self._no_env_runner_iterations = 0
        self._env_runner_restarts = 0

    def step(self) -> dict:
        result = super().step()
        env_runner_results = result.get(ENV_RUNNER_RESULTS, {})
        was_active = self._cc_schedule.active
        # An asynchronous algorithm (IMPALA) may report an iteration in which no
        # sample arrived: no steps (RLlib reports NaN then), no episode length.
        env_steps = env_runner_results.get(NUM_ENV_STEPS_SAMPLED, 0)
        self._cc_schedule.observe(
            int(env_steps) if math.isfinite(env_steps) else 0,
            env_runner_results.get(EPISODE_LEN_MEAN),
        )
        self._check_env_runners(int(env_steps) if math.isfinite(env_steps) else 0)
        if self._cc_schedule.active != was_active:
            self._push_cc_state()
        result[RESULTS_KEY] = {
            "cc_active": float(self._cc_schedule.active),
            "cc_switch_env_step": _or_minus_one(self._cc_schedule.switch_env_step),
            "env_steps": self._cc_schedule.env_steps,
            **navigation_efficiencies(result),
        }
        return result

    def _check_env_runners(self, env_steps: int) -> None:
        """Raises NoEnvRunnerError when the env runners have sampled nothing for too long.

        Only where there are remote env runners (num_env_runners > 0). After
        NO_ENV_RUNNER_LIMIT_S seconds (and NO_ENV_RUNNER_MIN_ITERATIONS
        iterations) without a sampled step, one env is created and reset as
        the runners' first sample does: if that raises, or a runner is
        unhealthy or was restarted, the trial fails with the env's error.
        (An env that breaks at its first reset fails every sample call, and
        RLlib only logs it: the runner stays "healthy", IMPALA iterates at 0
        steps.) Healthy runners whose env works are slow, not dead: the clock
        starts again. The clock starts when the algorithm is built or last
        sampled, so a run whose runners never work fails NO_ENV_RUNNER_LIMIT_S
        after its build, plus at most one iteration and the env probe.
        """
        group = self.env_runner_group
        if group is None or group.num_remote_env_runners() == 0:
            return
        now = time.monotonic()
        if env_steps > 0:
            self._env_runners_seen_at, self._no_env_runner_iterations = now, 0
            self._env_runner_restarts = group.num_remote_worker_restarts()
            return
        self._no_env_runner_iterations += 1
        waited = now - self._env_runners_seen_at
        if (
            waited < NO_ENV_RUNNER_LIMIT_S
            or self._no_env_runner_iterations < NO_ENV_RUNNER_MIN_ITERATIONS
        ):
            return
        restarts = group.num_remote_worker_restarts()
        failing = restarts > self._env_runner_restarts or (
            group.num_healthy_remote_env_runners() < group.num_remote_env_runners()
        )
        cause = env_creation_error(self.config.env, dict(self.config.env_config or {}))
        if cause is None and not failing:
            # Healthy runners and an env that works: slow, not dead; look again later.
            self._env_runners_seen_at, self._no_env_runner_iterations = now, 0
            return
        raise NoEnvRunnerError(
            f"no env runner of {group.num_remote_env_runners()} has sampled a step in "
            f"{waited:.0f} s ({self._no_env_runner_iterations} iterations, "
            f"{group.num_healthy_remote_env_runners()} healthy, {restarts} restarts)"
            + (
                f"; creating and resetting the env with this trial's env_config raises {cause}"
                if cause
                else "; creating and resetting one env again worked: see the env runners' logs"
            )
        )

    def get_state(self, components=None, *, not_components=None, **kwargs) -> dict:
        state = super().get_state(components, not_components=not_components, **kwargs)
        state[CC_STATE_KEY] = self._cc_schedule.get_state()
        return state

    def set_state(self, state: dict) -> None:
        super().set_state(state)
        if CC_STATE_KEY in state:
            self._cc_schedule.set_state(state[CC_STATE_KEY])
            self._push_cc_state()

    def save_to_path(self, path=None, *, state=None, filesystem=None, use_msgpack=False) -> str:
        """RLlib's save, then the checkpoint's signed manifest (Tune's checkpoints come here too).

        ``dve_manifest.json`` holds every file's SHA-256 and an HMAC with the
        checkpoint key of the machine this runs on (the trial's node under
        Tune: see docs/scaling.md); ``rllib evaluate`` and ``--resume`` check
        it before unpickling anything. A checkpoint written straight to a
        remote filesystem (a URI) is not signed: Tune writes locally first.
        """
        from dve_rllib.checkpoint.manifest import write_manifest

        written = super().save_to_path(
            path, state=state, filesystem=filesystem, use_msgpack=use_msgpack
        )
        if _is_local(written, filesystem):
            write_manifest(written)
        else:
            logger.warning("%s: a checkpoint on a remote filesystem is not signed", written)
        return written

    def _push_cc_state(self) -> None:
        active, step = self._cc_schedule.active, self._cc_schedule.switch_env_step
        self.learner_group.foreach_learner(lambda learner: learner.set_cc_state(active, step))


def navigation_efficiencies(result: dict) -> dict[str, float]:
    """Table 1's navigation efficiency (x 1e-2) of the training and the evaluation episodes."""
    out = {}
    groups = {
        "train": result.get(ENV_RUNNER_RESULTS, {}),
        "evaluation": result.get(EVALUATION_RESULTS, {}).get(ENV_RUNNER_RESULTS, {}),
    }
    for name, metrics in groups.items():
        if EPISODE_RETURN_MEAN in metrics and EPISODE_LEN_MEAN in metrics:
            efficiency = navigation_efficiency(
                metrics[EPISODE_RETURN_MEAN], metrics[EPISODE_LEN_MEAN]
            )
            out[f"{name}_navigation_efficiency_x1e-2"] = efficiency * NAV_EFFICIENCY_DISPLAY_SCALE
    return out


def _is_local(path: str, filesystem) -> bool:
    if filesystem is not None:
        import pyarrow.fs

        return isinstance(filesystem, pyarrow.fs.LocalFileSystem)
    return "://" not in str(path)


def _or_minus_one(value: int | None) -> int:
    return -1 if value is None else value
