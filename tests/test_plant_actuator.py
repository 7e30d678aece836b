"""The EPS angle loop: dead time, rate limit, first-order lag, end stop, faults."""

from __future__ import annotations

import math

import pytest

from plant_emulator.actuator import (
    ActuatorFaultMode,
    ActuatorParams,
    actuator_step,
    initial_actuator_state,
    road_wheel_angle_rad,
)

DT = 0.001
PARAMS = ActuatorParams()  # 0.05 s dead time, 0.08 s lag, 30 deg/s


def _step_response(params, target_rad, duration_s=1.5):
    state = initial_actuator_state(params, DT)
    angles, rates = [], []
    for i in range(round(duration_s / DT)):
        angles.append(state.angle_rad)
        rates.append(state.rate_radps)
        state = actuator_step(state, target_rad, params, i * DT, DT)
    return angles, rates


def test_large_step_shows_dead_time_then_rate_limit_then_lag():
    target = math.radians(10.0)
    angles, rates = _step_response(PARAMS, target)
    n_dead = round(PARAMS.dead_time_s / DT)
    # Dead time: not a hair of motion before it, motion right after.
    assert all(a == 0.0 for a in angles[: n_dead + 1])
    assert angles[n_dead + 2] > 0.0
    # Rate limit: the wheel slews at exactly 30 deg/s while the error is large ...
    assert max(rates) == pytest.approx(PARAMS.rate_limit_radps, rel=1e-9)
    slewing = [r for r, a in zip(rates[n_dead + 2:], angles[n_dead + 2:], strict=True)
               if target - a > 2 * PARAMS.rate_limit_radps * PARAMS.time_constant_s]
    assert len(slewing) > 150  # (10 - 4.8) deg at 30 deg/s
    assert all(r == pytest.approx(PARAMS.rate_limit_radps, rel=1e-9) for r in slewing)
    # ... and ends as a first-order lag: the remaining error shrinks by e every time constant.
    i1 = next(i for i, a in enumerate(angles) if target - a < math.radians(0.5))
    i2 = i1 + round(PARAMS.time_constant_s / DT)
    ratio = (target - angles[i2]) / (target - angles[i1])
    assert ratio == pytest.approx(math.exp(-1.0), rel=0.01)
    assert angles[-1] == pytest.approx(target, abs=1e-6)


def test_small_step_is_a_pure_lag_after_the_dead_time():
    """A 0.5 deg step never reaches the rate limit: 63.2 % one time constant after the dead
    time."""
    target = math.radians(0.5)
    angles, rates = _step_response(PARAMS, target)
    assert max(rates) < PARAMS.rate_limit_radps
    i = round((PARAMS.dead_time_s + PARAMS.time_constant_s) / DT) + 1
    assert angles[i] / target == pytest.approx(1 - math.exp(-1.0), rel=0.02)


def test_mechanical_end_stop_at_25_deg():
    angles, _ = _step_response(PARAMS, math.radians(40.0), duration_s=3.0)
    assert max(angles) == pytest.approx(math.radians(25.0), rel=1e-12)


def test_zero_dead_time_and_zero_lag():
    params = ActuatorParams(dead_time_s=0.0, time_constant_s=0.0)
    angles, _ = _step_response(params, math.radians(0.01), duration_s=0.01)
    assert angles[1] == pytest.approx(math.radians(0.01))


def test_stuck_fault_freezes_the_wheel():
    params = ActuatorParams(fault=ActuatorFaultMode.STUCK, fault_at_s=0.2)
    angles, rates = _step_response(params, math.radians(10.0), duration_s=1.0)
    frozen = angles[201]
    assert frozen > 0.0
    assert all(a == frozen for a in angles[201:])
    assert all(r == 0.0 for r in rates[202:])


def test_offset_fault_moves_the_road_wheel_not_the_sensor():
    params = ActuatorParams(fault=ActuatorFaultMode.OFFSET, fault_at_s=1.0,
                            fault_offset_rad=math.radians(1.0))
    state = initial_actuator_state(params, DT, angle_rad=math.radians(2.0))
    assert road_wheel_angle_rad(state, params, 0.5) == pytest.approx(math.radians(2.0))
    assert road_wheel_angle_rad(state, params, 1.0) == pytest.approx(math.radians(3.0))
    near_stop = initial_actuator_state(params, DT, angle_rad=math.radians(24.5))
    assert road_wheel_angle_rad(near_stop, params, 2.0) == pytest.approx(math.radians(25.0))


@pytest.mark.parametrize("field, value", [("dead_time_s", -0.01), ("rate_limit_radps", 0.0),
                                          ("time_constant_s", float("inf")),
                                          ("command_timeout_s", 0.0)])
def test_bad_parameters_are_refused_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        ActuatorParams(**{field: value})
