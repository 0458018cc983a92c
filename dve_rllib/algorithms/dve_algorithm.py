"""DVEAlgorithmMixin: the algorithm side of L_CC: the schedule, its state, its results.

Goes in front of an RLlib ``Algorithm`` (``DVEPPO``, ``DVEIMPALA``). The
schedule lives here, not in the learners: it reads the env runners' episode
lengths, is saved with the algorithm's state, and is pushed to every
learner, so that all data-parallel learners use the same switch.
"""

from __future__ import annotations

import math

from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, EPISODE_LEN_MEAN, NUM_ENV_STEPS_SAMPLED

CC_STATE_KEY = "dve_cc_schedule"
RESULTS_KEY = "dve"


class DVEAlgorithmMixin:
    """Owns the L_CC schedule, reports it under ``result["dve"]`` and checkpoints it."""

    def setup(self, config) -> None:
        super().setup(config)
        self._cc_schedule = self.config.make_cc_schedule()
        self._push_cc_state()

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
        if self._cc_schedule.active != was_active:
            self._push_cc_state()
        result[RESULTS_KEY] = {
            "cc_active": float(self._cc_schedule.active),
            "cc_switch_env_step": _or_minus_one(self._cc_schedule.switch_env_step),
            "env_steps": self._cc_schedule.env_steps,
        }
        return result

    def get_state(self, components=None, *, not_components=None, **kwargs) -> dict:
        state = super().get_state(components, not_components=not_components, **kwargs)
        state[CC_STATE_KEY] = self._cc_schedule.get_state()
        return state

    def set_state(self, state: dict) -> None:
        super().set_state(state)
        if CC_STATE_KEY in state:
            self._cc_schedule.set_state(state[CC_STATE_KEY])
            self._push_cc_state()

    def _push_cc_state(self) -> None:
        active, step = self._cc_schedule.active, self._cc_schedule.switch_env_step
        self.learner_group.foreach_learner(lambda learner: learner.set_cc_state(active, step))


def _or_minus_one(value: int | None) -> int:
    return -1 if value is None else value
