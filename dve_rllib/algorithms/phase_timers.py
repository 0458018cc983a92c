"""PhaseTimersMixin: timers over the phases of a learner update, for any RLlib torch learner.

Logs ``learners/__all_modules__/dve_timers/<phase>_s`` (seconds summed over
one training iteration) for each of :data:`LEARNER_PHASES`; under
``torch_compile_learner`` only the learner connector (a timer inside the
compiled step would break its graph).
"""

from __future__ import annotations

import time

from ray.rllib.utils.metrics import ALL_MODULES

# Learner-result keys (all modules) of the phase timers: (ALL_MODULES, DVE_TIMERS, phase + "_s").
DVE_TIMERS = "dve_timers"
LEARNER_PHASES = (
    "learner_connector",
    "minibatch_update",  # the next five together, per minibatch
    "forward",
    "loss",
    "backward",
    "gradient_clipping",
    "optimizer",
)


class PhaseTimersMixin:
    """Times the learner connector and the steps of each minibatch update."""

    def _log_seconds(self, phase: str, seconds: float) -> None:
        self.metrics.log_value((ALL_MODULES, DVE_TIMERS, f"{phase}_s"), seconds, reduce="sum")

    # Private Learner hook (rllib_private.py): the learner connector pipeline runs in it.
    def _make_batch_if_necessary(self, training_data):
        start = time.perf_counter()
        try:
            return super()._make_batch_if_necessary(training_data)
        finally:
            self._log_seconds("learner_connector", time.perf_counter() - start)

    # Private TorchLearner hook (rllib_private.py): one minibatch's forward, loss,
    # backward, clipping and step (the public update() spans all minibatches).
    def _uncompiled_update(self, batch, **kwargs):
        if self.config.torch_compile_learner:
            return super()._uncompiled_update(batch, **kwargs)
        start = time.perf_counter()
        self._timed_in_update = 0.0
        out = super()._uncompiled_update(batch, **kwargs)
        total = time.perf_counter() - start
        self._log_seconds("minibatch_update", total)
        # forward_train runs between the timed steps: the rest is the forward pass.
        self._log_seconds("forward", max(0.0, total - self._timed_in_update))
        return out

    def _timed_step(self, phase: str, step, *args, **kwargs):
        if self.config.torch_compile_learner:
            return step(*args, **kwargs)
        start = time.perf_counter()
        out = step(*args, **kwargs)
        elapsed = time.perf_counter() - start
        self._timed_in_update = getattr(self, "_timed_in_update", 0.0) + elapsed
        self._log_seconds(phase, elapsed)
        return out

    def compute_losses(self, **kwargs):
        return self._timed_step("loss", super().compute_losses, **kwargs)

    def compute_gradients(self, *args, **kwargs):
        return self._timed_step("backward", super().compute_gradients, *args, **kwargs)

    def postprocess_gradients(self, *args, **kwargs):
        return self._timed_step("gradient_clipping", super().postprocess_gradients, *args, **kwargs)

    def apply_gradients(self, *args, **kwargs):
        return self._timed_step("optimizer", super().apply_gradients, *args, **kwargs)
