"""CCSchedule: when the confusion-contribution loss L_CC is switched on (paper sec. 4.2 and 6).

Plain Python: the algorithm feeds one observation per training iteration (env
steps sampled in it, smoothed mean episode length) and reads ``active``; the
state is a small dict saved in checkpoints. ``"off"``: never; ``"always"``:
from the first update; ``"after"``: once ``after_env_steps`` env steps were
sampled; ``"plateau"``: once the mean episode length levels off (the rule,
and why the schedule counts env steps itself: docs/model.md).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from dve_rllib.options import DVE_DEFAULTS, SCHEDULES

__all__ = ["SCHEDULES", "CCSchedule", "PlateauRule"]


@dataclass
class PlateauRule:
    """Parameters of the ``plateau`` schedule (the rule: docs/model.md)."""

    window_env_steps: int = DVE_DEFAULTS["dve_plateau_window_env_steps"]
    min_growth: float = DVE_DEFAULTS["dve_plateau_min_growth"]
    patience: int = DVE_DEFAULTS["dve_plateau_patience"]
    min_env_steps: int = DVE_DEFAULTS["dve_plateau_min_env_steps"]

    def check(self) -> None:
        if self.window_env_steps < 1:
            raise ValueError(f"plateau window_env_steps must be >= 1, got {self.window_env_steps}")
        if self.patience < 1:
            raise ValueError(f"plateau patience must be >= 1, got {self.patience}")
        if self.min_env_steps < 0:
            raise ValueError(f"plateau min_env_steps must be >= 0, got {self.min_env_steps}")
        if not math.isfinite(self.min_growth):
            raise ValueError(f"plateau min_growth must be finite, got {self.min_growth}")


@dataclass
class CCSchedule:
    """Decides per training iteration whether L_CC is on; checkpointable."""

    kind: str = "always"
    after_env_steps: int = 0
    plateau: PlateauRule = field(default_factory=PlateauRule)

    # State (saved by get_state()).
    env_steps: int = 0
    active: bool = False
    switch_env_step: int | None = None
    _flat_iterations: int = 0
    _history: deque = field(default_factory=deque)  # (env_steps, mean episode length)

    def __post_init__(self) -> None:
        if self.kind not in SCHEDULES:
            raise ValueError(f"unknown L_CC schedule {self.kind!r}; allowed: {list(SCHEDULES)}")
        if self.after_env_steps < 0:
            raise ValueError(f"after_env_steps must be >= 0, got {self.after_env_steps}")
        self.plateau.check()
        if self.kind == "always":
            self._switch_on()
        elif self.kind == "after" and self.after_env_steps == 0:
            self._switch_on()

    def observe(self, env_steps_this_iter: int, episode_len_mean: float | None) -> bool:
        """Feeds one training iteration; returns whether L_CC is on from now on."""
        if env_steps_this_iter < 0:
            raise ValueError(f"env_steps_this_iter must be >= 0, got {env_steps_this_iter}")
        self.env_steps += int(env_steps_this_iter)
        if self.active or self.kind in ("off", "always"):
            return self.active
        if self.kind == "after":
            if self.env_steps >= self.after_env_steps:
                self._switch_on()
        elif self._plateau_reached(episode_len_mean):
            self._switch_on()
        return self.active

    def _plateau_reached(self, episode_len_mean: float | None) -> bool:
        if episode_len_mean is None or not math.isfinite(episode_len_mean):
            return False
        rule = self.plateau
        now = self.env_steps
        self._history.append((now, float(episode_len_mean)))
        # Keep exactly one entry at or before the window start: it is L_then.
        while len(self._history) >= 2 and self._history[1][0] <= now - rule.window_env_steps:
            self._history.popleft()
        then_steps, then_len = self._history[0]
        if then_steps > now - rule.window_env_steps:
            return False  # history shorter than one window
        growth = (episode_len_mean - then_len) / max(then_len, 1.0)
        self._flat_iterations = self._flat_iterations + 1 if growth <= rule.min_growth else 0
        return self._flat_iterations >= rule.patience and now >= rule.min_env_steps

    def _switch_on(self) -> None:
        self.active = True
        self.switch_env_step = self.env_steps

    # --- checkpointing ---------------------------------------------------------------

    def get_state(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "env_steps": self.env_steps,
            "active": self.active,
            "switch_env_step": self.switch_env_step,
            "flat_iterations": self._flat_iterations,
            "history": list(self._history),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Restores the counters and the switch.

        A checkpoint from a run with another schedule kind restores only the
        step count and an already-made switch; a switch already made stays on,
        unless this schedule is ``"off"``.
        """
        self.env_steps = int(state["env_steps"])
        if state["kind"] == self.kind:
            self._flat_iterations = int(state["flat_iterations"])
            self._history = deque(tuple(item) for item in state["history"])
        if state["active"] and self.kind != "off":
            self.active = True
            self.switch_env_step = state["switch_env_step"]
