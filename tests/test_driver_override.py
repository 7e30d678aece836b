"""The driver's override (controller.node.driver_override): the brake and the hand torque take
the wheel back, at the threshold and just short of it, and the controller engages again only on
a new engage edge; the mode machine puts an override before everything, FAULT included."""

from __future__ import annotations

import pytest

from controller.node.driver_override import OverrideState, next_override
from controller.node.modes import FaultReason, Mode, ModeInputs, ModeState, NodeConfig, next_mode

CFG = NodeConfig()
THRESHOLD = CFG.driver_torque_threshold_nm
HOLD = CFG.driver_torque_time_s
CYCLE = 0.02


def run(state: OverrideState, t0: float, duration: float, *, engage: bool = True,
        brake: bool = False, torque: float = 0.0, eps: bool = False) -> tuple[OverrideState,
                                                                              float]:
    """Cycles every 20 ms over [t0, t0 + duration); the state and the time after them."""
    t = t0
    for _ in range(round(duration / CYCLE)):
        state = next_override(state, t, engage, brake, torque, THRESHOLD, HOLD, eps)
        t += CYCLE
    return state, t


def test_defaults_are_a_firm_hand_held_a_tenth_of_a_second() -> None:
    assert THRESHOLD == 1.5 and HOLD == 0.1


def test_the_brake_releases_at_once_and_stays_released_until_the_request_drops() -> None:
    s = next_override(OverrideState(), 1.0, True, True, 0.0, THRESHOLD, HOLD)
    assert s.released_by is FaultReason.DRIVER_BRAKE
    s, t = run(s, 1.02, 1.0)  # pedal released, request still on: still released
    assert s.released_by is FaultReason.DRIVER_BRAKE
    s, t = run(s, t, 0.04, engage=False)
    assert s.released_by is FaultReason.NONE
    s, _ = run(s, t, 0.1)
    assert s.released_by is FaultReason.NONE


@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["left", "right"])
def test_a_torque_at_the_threshold_held_for_the_time_releases(sign: float) -> None:
    s, t = run(OverrideState(), 0.0, HOLD, torque=sign * THRESHOLD)  # held just short of it
    assert s.released_by is FaultReason.NONE
    s = next_override(s, t, True, False, sign * THRESHOLD, THRESHOLD, HOLD)  # held HOLD
    assert s.released_by is FaultReason.DRIVER_TORQUE


def test_a_torque_just_below_the_threshold_never_releases() -> None:
    s, _ = run(OverrideState(), 0.0, 5.0, torque=THRESHOLD - 0.001)
    assert s == OverrideState()


def test_short_pulses_do_not_add_up() -> None:
    s, t = OverrideState(), 0.0
    for _ in range(20):  # 80 ms pushes, 20 ms let go: a hand brushing the wheel
        s, t = run(s, t, 0.08, torque=2.0 * THRESHOLD)
        s, t = run(s, t, 0.02)
    assert s.released_by is FaultReason.NONE


def test_the_eps_giving_the_wheel_to_the_driver_releases_at_once() -> None:
    s = next_override(OverrideState(), 0.0, True, False, 0.0, THRESHOLD, HOLD, True)
    assert s.released_by is FaultReason.DRIVER_TORQUE


def test_a_clock_gone_back_restarts_the_hold_time() -> None:
    s, _ = run(OverrideState(), 10.0, 0.06, torque=2.0)
    s = next_override(s, 5.0, True, False, 2.0, THRESHOLD, HOLD)  # 5 s back
    assert s.released_by is FaultReason.NONE and s.torque_since_s == 5.0
    s = next_override(s, 5.0 + HOLD + CYCLE, True, False, 2.0, THRESHOLD, HOLD)
    assert s.released_by is FaultReason.DRIVER_TORQUE


def test_a_takeover_before_engaging_also_needs_a_new_edge() -> None:
    """The driver holding the wheel, or braking, with the request on: the controller must not
    take the wheel the moment the hands let go."""
    s, t = run(OverrideState(), 0.0, 0.2, brake=True)
    s, t = run(s, t, 1.0)
    assert s.released_by is FaultReason.DRIVER_BRAKE


@pytest.mark.parametrize("mode", [Mode.ACTIVE, Mode.DEGRADED, Mode.FAULT, Mode.STANDBY])
@pytest.mark.parametrize("reason", [FaultReason.DRIVER_TORQUE, FaultReason.DRIVER_BRAKE])
def test_an_override_puts_every_mode_in_standby(mode: Mode, reason: FaultReason) -> None:
    state = ModeState(mode, FaultReason.POSE_STALE if mode in (Mode.DEGRADED, Mode.FAULT)
                      else FaultReason.NONE, 0.0 if mode is Mode.DEGRADED else None)
    out = next_mode(state, ModeInputs(0.1, FaultReason.NONE, True, False, True, reason), 0.2)
    assert out == ModeState(Mode.STANDBY, reason)


def test_an_override_with_an_input_lost_is_off_with_the_input_s_reason() -> None:
    out = next_mode(ModeState(Mode.ACTIVE), ModeInputs(
        0.1, FaultReason.POSE_STALE, True, False, True, FaultReason.DRIVER_BRAKE), 0.2)
    assert out == ModeState(Mode.OFF, FaultReason.POSE_STALE)


def test_without_an_override_nothing_changes() -> None:
    out = next_mode(ModeState(Mode.STANDBY), ModeInputs(0.1, FaultReason.NONE, True, False,
                                                       True, FaultReason.NONE), 0.2)
    assert out == ModeState(Mode.ACTIVE)


@pytest.mark.parametrize(("field", "value"), [("driver_torque_threshold_nm", 0.0),
                                              ("driver_torque_time_s", -0.1),
                                              ("driver_torque_threshold_nm", float("nan"))])
def test_thresholds_are_checked(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        NodeConfig(**{field: value})
