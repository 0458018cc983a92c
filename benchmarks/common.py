"""Helpers the benchmark scripts share: settings errors and argument types, timers, medians,
the phases of an RLlib result, the local Ray head."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]


class SettingError(ValueError):
    """A bad setting; ``flag`` names the command-line flag it comes from."""

    def __init__(self, flag: str, message: str):
        super().__init__(f"{flag}: {message}")
        self.flag = flag
        self.message = message


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive integer")
    return value


def json_object(text: str) -> dict[str, Any]:
    """argparse type: a JSON object."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"{text!r} is not valid JSON ({exc})") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"{text!r} is not a JSON object")
    return value


def check_positive_ints(values: dict[str, Any]) -> None:
    """Raises SettingError for the first flag whose value is not an int >= 1."""
    for flag, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise SettingError(flag, f"{value!r} is not a positive integer")


def loadavg() -> float | None:
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


class Stopwatch:
    """Wall and process CPU time of the calls it times, and the load average around them."""

    def __init__(self) -> None:
        self.samples: list[tuple[float, float]] = []  # (wall, process cpu) per call
        self.loadavg_before = loadavg()

    def timed(self, fn: Callable[..., Any], *args: Any) -> float:
        """Calls ``fn(*args)``; returns its wall time in seconds."""
        cpu, start = time.process_time(), time.perf_counter()
        fn(*args)
        wall = time.perf_counter() - start
        self.samples.append((wall, time.process_time() - cpu))
        return wall

    def contention(self) -> dict[str, float | None]:
        # Process CPU time / wall time over the timed calls: near the thread count on an
        # idle machine, lower when other processes took the cores.
        wall = sum(w for w, _ in self.samples)
        cpu = sum(c for _, c in self.samples)
        return {
            "cpu_per_wall": cpu / wall if wall > 0 else None,
            "loadavg_1min_before": self.loadavg_before,
            "loadavg_1min_after": loadavg(),
        }


def median_per_key(rows: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Per key of the first row, the median of the rows' values that are not None."""
    return {
        key: statistics.median(values)
        for key in (rows[0] if rows else {})
        if (values := [row[key] for row in rows if row.get(key) is not None])
    }


def error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"[:4000]


def jsonable(value: Any) -> Any:
    """``value`` with tuples as lists, keys as strings and anything else unknown as its repr."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return repr(value)


def inner_phases(result: dict, steps_per_runner: int) -> dict[str, float | None]:
    """The env runners' and the learner's phases of one iteration, from its result dict."""
    # dve_rllib (RLlib) is imported here, not at the top: --help answers without loading it.
    from dve_rllib.algorithms.phase_timers import DVE_TIMERS, LEARNER_PHASES

    runners = result.get("env_runners", {})

    def per_step(*keys):
        node = runners
        for key in keys:
            node = node.get(key, {}) if isinstance(node, dict) else {}
        return node if isinstance(node, (int, float)) else None

    phases: dict[str, float | None] = {}
    for name, keys in (
        ("env_step_s", ("env_step_timer",)),
        ("module_inference_s", ("rlmodule_inference_timer",)),
        ("env_to_module_connector_s", ("env_to_module_connector", "connector_pipeline_timer")),
        ("module_to_env_connector_s", ("module_to_env_connector", "connector_pipeline_timer")),
    ):
        mean = per_step(*keys)
        phases[name] = None if mean is None else mean * steps_per_runner
    sample = per_step("sample")
    known = [v for v in phases.values() if v is not None]
    phases["env_runner_sample_s"] = sample
    phases["episode_bookkeeping_s"] = (
        None if sample is None or len(known) < 4 else max(0.0, sample - sum(known))
    )
    learner = result.get("learners", {}).get("__all_modules__", {}).get(DVE_TIMERS, {})
    for name in LEARNER_PHASES:
        key = name if name.startswith("learner") else f"learner_{name}"
        phases[f"{key}_s"] = learner.get(f"{name}_s")
    return phases


@contextlib.contextmanager
def local_ray(num_cpus: int, num_gpus: int = 0, address: str | None = None) -> Iterator[None]:
    """Ray initialised on a loopback-only local head (or joined at ``address``), then shut down."""
    import ray

    from dve_rllib.local_ray.head import start_local_head

    head = None if address else start_local_head(num_cpus=num_cpus, num_gpus=num_gpus)
    try:
        ray.init(address=address or head.address, log_to_driver=False)
        yield
    finally:
        ray.shutdown()
        if head is not None:
            head.stop()
