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

from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    EPISODE_LEN_MEAN,
    EPISODE_RETURN_MEAN,
    EVALUATION_RESULTS,
    NUM_ENV_STEPS_SAMPLED,
)

from dve_rllib.metrics import NAV_EFFICIENCY_DISPLAY_SCALE, navigation_efficiency

logger = logging.getLogger(__name__)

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
            **navigation_efficiencies(result),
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

    def save_to_path(self, path=None, *, state=None, filesystem=None, use_msgpack=False) -> str:
        """RLlib's save, then the checkpoint's signed manifest (Tune's checkpoints come here too).

        ``dve_manifest.json`` holds every file's SHA-256 and an HMAC with the
        checkpoint key of the machine this runs on (the trial's node under
        Tune: see docs/scaling.md); ``rllib evaluate`` and ``--resume`` check
        it before unpickling anything. A checkpoint written straight to a
        remote filesystem (a URI) is not signed: Tune writes locally first.
        """
        from dve_rllib.analysis.checkpoints import write_manifest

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
