"""Running mean and variance, mergeable across processes (plain numpy).

The statistics behind reward normalisation as OpenAI baselines' VecNormalize
keeps them (``RunningMeanStd``): the same initial state (mean 0, variance 1,
count 1e-4) and the same parallel update (Chan et al.), so that several env
runners' statistics combine into exactly the statistics of all their samples.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

#: baselines' initial count: a prior of mean 0 and variance 1 with almost no weight.
INITIAL_COUNT = 1e-4


@dataclasses.dataclass
class RunningMeanStd:
    """Mean, (population) variance and count of the samples seen so far."""

    mean: float = 0.0
    var: float = 1.0
    count: float = INITIAL_COUNT

    @classmethod
    def empty(cls) -> RunningMeanStd:
        """No samples at all: the identity of :meth:`combine` (for deltas between syncs)."""
        return cls(mean=0.0, var=0.0, count=0.0)

    def update(self, samples: np.ndarray) -> None:
        """Adds a batch of samples (any shape; all elements count)."""
        samples = np.asarray(samples, dtype=np.float64).ravel()
        if samples.size:
            self.combine(RunningMeanStd(float(samples.mean()), float(samples.var()), samples.size))

    def combine(self, other: RunningMeanStd) -> None:
        """Adds the samples summarised by ``other`` (the parallel variance formula)."""
        if other.count == 0:
            return
        total = self.count + other.count
        delta = other.mean - self.mean
        m2 = self.var * self.count + other.var * other.count
        m2 += delta * delta * self.count * other.count / total
        self.mean += delta * other.count / total
        self.var = m2 / total
        self.count = total

    def to_state(self) -> dict[str, float]:
        return {"mean": float(self.mean), "var": float(self.var), "count": float(self.count)}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> RunningMeanStd:
        return cls(float(state["mean"]), float(state["var"]), float(state["count"]))
