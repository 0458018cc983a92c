"""The L_CC schedules (dve_rllib.algorithms.cc_schedule) on episode-length curves."""

import json
import math

import numpy as np
import pytest

from dve_rllib.algorithms.cc_schedule import CCSchedule, PlateauRule

STEPS_PER_ITER = 100_000
RULE = PlateauRule(window_env_steps=2_000_000, min_growth=0.05, patience=3)


def saturating_curve(num_iters, tau=10_000_000, top=400.0, noise=0.0, seed=0):
    """Mean episode length that rises and levels off (like the paper's FruitBot curve)."""
    rng = np.random.default_rng(seed)
    steps = np.arange(1, num_iters + 1) * STEPS_PER_ITER
    lengths = 20 + top * (1 - np.exp(-steps / tau))
    return lengths * (1 + noise * rng.standard_normal(num_iters))


def run(schedule, curve):
    """Feeds the curve; returns the iteration index at which L_CC switched on, or None."""
    for i, length in enumerate(curve):
        if schedule.observe(STEPS_PER_ITER, length):
            return i
    return None


def test_always_is_on_from_the_start_and_off_never():
    always = CCSchedule(kind="always")
    assert always.active and always.switch_env_step == 0
    off = CCSchedule(kind="off")
    assert run(off, saturating_curve(300)) is None
    assert not off.active


def test_after_switches_at_the_step_threshold():
    schedule = CCSchedule(kind="after", after_env_steps=1_250_000)
    switched = run(schedule, [10.0] * 50)
    assert switched == 12  # the 13th iteration reaches 1.3M >= 1.25M steps
    assert schedule.switch_env_step == 1_300_000


def test_plateau_switches_after_the_knee_of_a_saturating_curve():
    curve = saturating_curve(400, noise=0.02)
    schedule = CCSchedule(kind="plateau", plateau=RULE)
    switched = run(schedule, curve)
    assert switched is not None
    steps = (switched + 1) * STEPS_PER_ITER
    # Not while the length still grows fast (below ~80% of its final value)...
    assert curve[switched] > 0.8 * curve[-1]
    # ...and well before the end of training.
    assert steps < 0.75 * 400 * STEPS_PER_ITER


def test_plateau_never_switches_while_the_length_keeps_growing():
    steps = np.arange(1, 401) * STEPS_PER_ITER
    linear = 20 + 1e-5 * steps  # +20 per 2M steps: 10% growth per window at the end
    assert run(CCSchedule(kind="plateau", plateau=RULE), linear) is None


def test_plateau_switches_when_the_length_starts_decreasing():
    rising = list(saturating_curve(60, tau=2_000_000))
    falling = [rising[-1] * (1 - 0.01 * k) for k in range(1, 60)]
    schedule = CCSchedule(kind="plateau", plateau=RULE)
    switched = run(schedule, rising + falling)
    assert switched is not None and switched < 60 + 30


def test_plateau_needs_patience_consecutive_flat_iterations():
    # Growing curve with one flat blip: the blip alone must not switch it on.
    steps = np.arange(1, 201) * STEPS_PER_ITER
    curve = list(20 + 2e-5 * steps)
    for i in range(100, 102):
        curve[i] = curve[80]
    assert run(CCSchedule(kind="plateau", plateau=RULE), curve) is None


def test_plateau_respects_min_env_steps_and_skips_missing_lengths():
    flat = [100.0] * 100
    late = CCSchedule(
        kind="plateau",
        plateau=PlateauRule(
            window_env_steps=500_000, min_growth=0.05, patience=1, min_env_steps=5_000_000
        ),
    )
    assert run(late, flat) == 49  # first iteration at >= 5M steps
    gaps = CCSchedule(kind="plateau", plateau=PlateauRule(window_env_steps=500_000, patience=1))
    assert run(gaps, [None, math.nan] * 10) is None
    assert gaps.env_steps == 20 * STEPS_PER_ITER


@pytest.mark.parametrize("kind", ["after", "plateau"])
def test_state_round_trip_continues_exactly_like_an_uninterrupted_run(kind):
    curve = saturating_curve(300, noise=0.02, seed=3)
    make = lambda: CCSchedule(kind=kind, after_env_steps=9_000_000, plateau=RULE)  # noqa: E731
    reference = make()
    expected = run(reference, curve)
    assert expected is not None and expected > 40

    first = make()
    assert run(first, curve[:40]) is None
    state = json.loads(json.dumps(first.get_state()))  # must survive a JSON round trip
    resumed = make()
    resumed.set_state(state)
    switched = run(resumed, curve[40:])
    assert switched is not None and 40 + switched == expected
    assert resumed.switch_env_step == reference.switch_env_step


def test_restored_switch_stays_on_and_keeps_its_step():
    schedule = CCSchedule(kind="after", after_env_steps=300_000)
    run(schedule, [10.0] * 5)
    state = schedule.get_state()
    restored = CCSchedule(kind="after", after_env_steps=300_000)
    restored.set_state(state)
    assert restored.active and restored.switch_env_step == 300_000
    # An "off" config never turns on, whatever the checkpoint says.
    off = CCSchedule(kind="off")
    off.set_state(state)
    assert not off.active


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"kind": "sometimes"}, "unknown L_CC schedule"),
        ({"kind": "after", "after_env_steps": -1}, "after_env_steps"),
        ({"kind": "plateau", "plateau": PlateauRule(patience=0)}, "patience"),
        ({"kind": "plateau", "plateau": PlateauRule(window_env_steps=0)}, "window_env_steps"),
    ],
)
def test_bad_schedule_parameters_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CCSchedule(**kwargs)


def _recorded_cartpole_curve():
    """(env steps, mean episode length) of a real DVEPPO run (record_cartpole_curve.py)."""
    import csv
    from pathlib import Path

    path = Path(__file__).parent / "data" / "cartpole_episode_len.csv"
    with path.open() as handle:
        return [
            (int(float(steps)), float(length)) for steps, length in list(csv.reader(handle))[1:]
        ]


@pytest.mark.parametrize("window, patience", [(6_000, 3), (10_000, 2), (10_000, 3), (20_000, 3)])
def test_plateau_on_a_recorded_curve_switches_after_the_rise(window, patience):
    # The recorded length rises from ~20 to ~150-180 within 36k steps, then
    # stays flat and noisy around 100-160 until 120k.
    curve = _recorded_cartpole_curve()
    schedule = CCSchedule(
        kind="plateau",
        plateau=PlateauRule(window_env_steps=window, min_growth=0.05, patience=patience),
    )
    previous = 0
    for steps, length in curve:
        schedule.observe(steps - previous, length)
        previous = steps
        if schedule.active:
            break
    assert schedule.active
    assert 36_000 <= schedule.switch_env_step <= 60_000
