"""The final steering gate: 25 deg, 15 deg/s, exact on the wire, whatever comes in."""

from __future__ import annotations

import functools
import itertools
import math
from pathlib import Path

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.law.limiter import LimitedCommand, SteeringLimits, limit

LIMITS = SteeringLimits()
Q = LIMITS.quantum_rad
MAX_ANGLE = math.radians(25.0)
MAX_STEP = math.radians(15.0) * 0.02
DBC = Path(__file__).resolve().parents[1] / "dbc" / "vehicle.dbc"


def _on_grid(angle: float) -> bool:
    """``angle`` is the float k * Q for the integer k the encoder recovers from it."""
    return angle == round(angle / Q) * Q


def test_quantised_limits_are_the_largest_multiples_within_the_limits():
    assert LIMITS.max_angle_quanta == 21816
    assert LIMITS.max_step_quanta == 261
    assert LIMITS.max_angle_quanta * Q <= MAX_ANGLE < (LIMITS.max_angle_quanta + 1) * Q
    assert LIMITS.max_step_quanta * Q <= MAX_STEP < (LIMITS.max_step_quanta + 1) * Q


def test_a_request_within_limits_passes_rounded_to_the_quantum():
    out = limit(0.001234567, 0.001)
    assert out.angle_quanta == 62 and out.angle_rad == 62 * Q
    assert not (out.angle_clipped or out.rate_clipped or out.non_finite or out.last_sent_repaired)


def test_exactly_at_the_angle_limit_is_not_clipped():
    top = LIMITS.max_angle_quanta * Q
    out = limit(top, top - 10 * Q)
    assert out.angle_rad == top and not out.angle_clipped and not out.rate_clipped


def test_one_quantum_past_the_angle_limit_is_clipped_to_it():
    top = LIMITS.max_angle_quanta * Q
    for sign in (1.0, -1.0):
        out = limit(sign * (top + Q), sign * top)
        assert out.angle_rad == sign * top
        assert out.angle_clipped and not out.rate_clipped


def test_exactly_one_full_step_is_not_rate_clipped():
    step = LIMITS.max_step_quanta * Q
    out = limit(0.1 + step, 0.1)
    assert out.angle_quanta == round(0.1 / Q) + LIMITS.max_step_quanta
    assert not out.rate_clipped


def test_one_quantum_more_than_a_step_is_rate_clipped():
    last = 0.1
    out = limit(last + (LIMITS.max_step_quanta + 1) * Q, last)
    assert out.angle_quanta == round(last / Q) + LIMITS.max_step_quanta
    assert out.rate_clipped and not out.angle_clipped
    down = limit(last - (LIMITS.max_step_quanta + 1) * Q, last)
    assert down.angle_quanta == round(last / Q) - LIMITS.max_step_quanta and down.rate_clipped


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, None, "0.1", True, object()])
def test_a_non_finite_request_moves_the_last_command_toward_zero_at_the_rate_limit(bad):
    last = 0.2
    out = limit(bad, last)
    assert out.non_finite
    assert out.angle_quanta == round(last / Q) - LIMITS.max_step_quanta
    neg = limit(bad, -last)
    assert neg.angle_quanta == -round(last / Q) + LIMITS.max_step_quanta


def test_a_non_finite_request_near_zero_lands_on_zero_and_stays():
    out = limit(math.nan, 3 * Q)
    assert out.angle_rad == 0.0 and out.non_finite and not out.rate_clipped
    assert limit(math.nan, out.angle_rad).angle_rad == 0.0


def test_repeated_nan_unwinds_to_zero_in_the_fewest_steps_the_rate_allows():
    angle = LIMITS.max_angle_quanta * Q
    steps = 0
    while angle != 0.0:
        nxt = limit(math.nan, angle).angle_rad
        assert abs(nxt) < abs(angle) and abs(nxt - angle) <= MAX_STEP
        angle, steps = nxt, steps + 1
    assert steps == math.ceil(LIMITS.max_angle_quanta / LIMITS.max_step_quanta)


def test_huge_finite_requests_are_clipped_without_overflow():
    for request in (1e308, -1e308, 5e-324):
        out = limit(request, 0.0)
        assert abs(out.angle_rad) <= MAX_STEP


def test_sign_change_at_full_rate_crosses_zero_one_step_at_a_time():
    angle = 0.05
    trace = [angle]
    for _ in range(40):
        angle = limit(-0.05, angle).angle_rad
        trace.append(angle)
    steps = [b - a for a, b in itertools.pairwise(trace)]
    assert trace[-1] == round(-0.05 / Q) * Q
    assert all(-MAX_STEP <= s <= 0.0 for s in steps)
    # It moves at the full rate until the target is within one step, and crosses zero.
    full = [s for s in steps if s != 0.0][:-1]
    assert all(s == pytest.approx(-LIMITS.max_step_quanta * Q, abs=1e-15) for s in full)
    assert min(trace) < 0.0 < max(trace)


@pytest.mark.parametrize("last", [math.nan, math.inf, -math.inf, None])
def test_a_non_finite_last_command_is_replaced_by_straight_ahead(last):
    out = limit(0.3, last)
    assert out.last_sent_repaired and out.rate_clipped
    assert out.angle_quanta == LIMITS.max_step_quanta


@pytest.mark.parametrize("last", [math.radians(40.0), -math.radians(40.0), 1e300])
def test_an_out_of_range_last_command_is_clamped_so_the_angle_bound_wins(last):
    out = limit(last, last)
    assert out.last_sent_repaired
    assert abs(out.angle_rad) == LIMITS.max_angle_quanta * Q
    toward_zero = limit(0.0, last)
    assert abs(toward_zero.angle_rad) == (LIMITS.max_angle_quanta - LIMITS.max_step_quanta) * Q


def test_a_last_command_off_the_grid_is_rounded_as_the_wire_carries_it():
    out = limit(0.0, 10.4 * Q)
    assert out.angle_rad == 0.0 and not out.last_sent_repaired


def test_limits_are_validated():
    with pytest.raises(ValueError, match="max_rate_radps"):
        SteeringLimits(max_rate_radps=-1.0)
    with pytest.raises(ValueError, match="quantum_rad"):
        SteeringLimits(quantum_rad=math.nan)
    with pytest.raises(ValueError, match="smaller than one"):
        SteeringLimits(max_rate_radps=1e-4)


def test_custom_limits_are_obeyed():
    lim = SteeringLimits(max_angle_rad=0.1, max_rate_radps=0.2, sample_time_s=0.01,
                         quantum_rad=1e-3)
    out = limit(1.0, 0.098, lim)
    assert out.angle_quanta == 100 and out.angle_clipped
    out = limit(-1.0, 0.0, lim)
    assert out.angle_quanta == -2 and out.rate_clipped


@pytest.mark.parametrize("field", ["max_angle_rad", "max_rate_radps"])
def test_limits_cannot_be_made_looser_than_the_safety_requirement(field: str):
    at_limit = getattr(SteeringLimits(), field)
    SteeringLimits(**{field: at_limit})  # exactly at the requirement: allowed
    with pytest.raises(ValueError, match="safety requirement"):
        SteeringLimits(**{field: math.nextafter(at_limit, 1.0) * 1.0001})


def test_an_early_command_moves_only_in_proportion_to_the_time_since_the_last():
    full = LIMITS.max_step_quanta
    assert limit(1.0, 0.0, LIMITS, elapsed_s=0.02).angle_quanta == full
    assert limit(1.0, 0.0, LIMITS, elapsed_s=0.5).angle_quanta == full  # no catching up
    half = limit(1.0, 0.0, LIMITS, elapsed_s=0.01).angle_quanta
    assert half * Q <= math.radians(15.0) * 0.01 and half >= full // 2 - 1
    assert limit(1.0, 0.0, LIMITS, elapsed_s=1e-4).angle_quanta * Q <= math.radians(15.0) * 1e-4
    for bad in (-0.01, math.nan, math.inf):
        assert limit(1.0, 0.0, LIMITS, elapsed_s=bad).angle_quanta == 0


requests = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-1.0, max_value=1.0),
    st.sampled_from([MAX_ANGLE, -MAX_ANGLE, MAX_ANGLE + Q, -MAX_ANGLE - Q, 0.0]),
    st.none(),
)


@settings(max_examples=300, deadline=None)
@given(first_last=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.none()),
       sequence=st.lists(requests, min_size=1, max_size=60))
def test_no_input_sequence_breaks_the_angle_or_rate_limit(first_last, sequence):
    previous = limit(0.0, first_last).angle_rad  # a first output from any start at all
    assert abs(previous) <= MAX_ANGLE and _on_grid(previous)
    for request in sequence:
        out = limit(request, previous)
        assert isinstance(out, LimitedCommand)
        assert abs(out.angle_rad) <= MAX_ANGLE
        assert abs(out.angle_rad - previous) <= MAX_STEP
        assert _on_grid(out.angle_rad)
        previous = out.angle_rad


@functools.lru_cache(maxsize=1)
def _steering_command():
    return cantools.database.load_file(str(DBC)).get_message_by_name("SteeringCommand")


@pytest.mark.skipif(not DBC.exists(), reason="dbc/vehicle.dbc not present")
@settings(max_examples=100, deadline=None)
@given(sequence=st.lists(requests, min_size=2, max_size=30))
def test_the_encoded_frames_themselves_obey_the_limits(sequence):
    message = _steering_command()
    signal = message.get_signal_by_name("SteerAngleCmd")
    previous_sent = 0.0
    previous_decoded = 0.0
    for request in sequence:
        out = limit(request, previous_sent)
        frame = message.encode({"E2E_CRC": 0, "E2E_Counter": 0, "SteerEnable": 1,
                                "SteerAngleCmd": out.angle_rad, "SecOC_Freshness": 0,
                                "SecOC_MAC": 0}, strict=True)
        decoded = message.decode(frame)["SteerAngleCmd"]
        assert signal.conversion.scaled_to_raw(out.angle_rad) == out.angle_quanta
        assert decoded == pytest.approx(out.angle_rad, abs=1e-12)
        assert abs(decoded) <= MAX_ANGLE
        assert abs(decoded - previous_decoded) <= MAX_STEP
        previous_sent, previous_decoded = out.angle_rad, decoded


def test_the_largest_whole_number_of_quanta_within_a_limit_survives_float_rounding():
    """Just below k quanta, x / q rounds up to k in floating point (k = 3, 6, 12, ... for
    2e-5): the step allowed is then k - 1 quanta, never one that passes the limit; exactly at
    k quanta it is k."""
    from controller.law.limiter import _floor_quanta

    q = 2e-5
    for k in range(1, 2000):
        exact = k * q
        below = math.nextafter(exact, 0.0)
        assert _floor_quanta(exact, q) == k
        n = _floor_quanta(below, q)
        assert n * q <= below < (n + 1) * q, k


def test_limits_allowing_one_quantum_a_sample_are_kept_and_none_refused():
    one = SteeringLimits(max_rate_radps=2e-5 / 0.02)  # exactly one quantum per sample
    assert one.max_step_quanta == 1
    out = limit(1.0, 0.0, one)
    assert out.angle_quanta == 1 and out.rate_clipped
    with pytest.raises(ValueError, match="never move"):
        SteeringLimits(max_rate_radps=math.nextafter(2e-5 / 0.02, 0.0))
    for field in ("max_angle_rad", "max_rate_radps", "sample_time_s", "quantum_rad"):
        with pytest.raises(ValueError, match=field):
            SteeringLimits(**{field: 0.0})
    # bounded: 1e20 s of sample time once had the quanta counted one by one past 2^53
    assert SteeringLimits(sample_time_s=1.0, quantum_rad=1e-9).max_step_quanta > 0
    for bad in ({"sample_time_s": 1.0 + 1e-9}, {"sample_time_s": 1e20},
                {"quantum_rad": math.nextafter(1e-9, 0.0)}):
        with pytest.raises(ValueError, match="at most 1 s"):
            SteeringLimits(**bad)


def test_a_finer_wire_keeps_the_same_limits():
    """A quantum of 1e-7 rad (a finer SteerAngleCmd than this DBC's): the limits hold in its
    quanta, 25 deg and 15 deg/s exactly as with 2e-5."""
    fine = SteeringLimits(quantum_rad=1e-7)
    assert fine.max_angle_quanta * 1e-7 <= math.radians(25.0) < (fine.max_angle_quanta + 1) * 1e-7
    out = limit(1.0, 0.0, fine)
    assert out.rate_clipped and 0.0 < out.angle_rad <= math.radians(15.0) * 0.02


def test_below_a_microsecond_a_fine_wire_still_moves_by_the_rate():
    """0.8 us after the last command, a 1e-7 rad wire allows the rate's 2 quanta: the step
    allowed follows the time however short it is."""
    fine = SteeringLimits(quantum_rad=1e-7)
    out = limit(1.0, 0.0, fine, elapsed_s=0.8e-6)
    assert out.angle_quanta == 2
    assert limit(1.0, 0.0, fine, elapsed_s=0.0).angle_quanta == 0
