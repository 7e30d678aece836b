"""The final steering gate: every command the controller sends passes through :func:`limit`.

Guarantee. For any requested value whatever (a float, NaN, +-inf, None, a value of the wrong
type) and any ``last_sent_rad`` whatever, :func:`limit` returns, without raising, an angle that

* is an exact integer multiple ``k * quantum_rad`` of the wire resolution of the DBC signal
  ``SteerAngleCmd`` (so encoding it is lossless: the frame carries exactly this value),
* satisfies ``|angle| <= max_angle_rad`` (25 deg road-wheel angle by default), and
* when ``last_sent_rad`` is the previous output of this function, satisfies
  ``|angle - last_sent_rad| <= max_rate_radps * min(elapsed_s, sample_time_s)`` (15 deg/s,
  i.e. 0.3 deg per 20 ms): a command sent early may move only in proportion to the time since
  the last one, so the rate holds over time and not only per frame.

The limits themselves are capped at the safety requirement: a ``SteeringLimits`` looser than
25 deg or 15 deg/s is refused, so no configuration file can widen them.

Both bounds hold after quantisation because they are enforced on the integer ``k``: the largest
admissible angle is ``floor(max_angle_rad / quantum_rad)`` quanta and the largest admissible step
``floor(max_rate_radps * sample_time_s / quantum_rad)`` quanta, each reduced further if float
rounding would put it a hair over the limit. With the defaults that is 21816 quanta
(0.43632 rad = 24.9992 deg) and 261 quanta per step (0.00522 rad = 0.2991 deg, 14.95 deg/s).

Bad inputs, and what happens to them:

* A non-finite (or non-numeric) request: the output is the last command moved toward zero at
  the rate limit (``non_finite`` is set). A controller that fails keeps neither its last wheel
  angle nor jumps; it unwinds to straight ahead as fast as the limit allows.
* A non-finite (or non-numeric) ``last_sent_rad``: there is no reference for the rate limit, so
  the straight-ahead wheel (0 rad) is taken as the reference; the output stays within one step
  of zero (``last_sent_repaired`` is set).
* ``last_sent_rad`` outside the angle range (for example a measured wheel angle used at start):
  it is first clamped to the range, so the angle bound wins over the rate bound; the output is
  within one step of the clamped value (``last_sent_repaired`` is set). A ``last_sent_rad`` that
  is not on the quantum grid is rounded to the nearest quantum, as the wire would carry it.

The function is pure: the caller keeps ``last_sent_rad`` (the angle of the frame actually sent)
and passes it back next cycle.
"""

from __future__ import annotations

import functools
import math
import numbers
from dataclasses import dataclass, fields
from typing import NamedTuple, TypeVar

_Num = TypeVar("_Num", int, float)

#: The safety requirement (paper eq. 37): road-wheel angle and rate, never to be exceeded.
MAX_ANGLE_RAD = math.radians(25.0)
MAX_RATE_RADPS = math.radians(15.0)


@dataclass(frozen=True)
class SteeringLimits:
    """Physical limits of the steering command (paper eq. 37) and its wire resolution.

    Attributes:
        max_angle_rad: largest road-wheel angle magnitude [rad] (25 deg).
        max_rate_radps: largest road-wheel angle rate [rad/s] (15 deg/s).
        sample_time_s: period between successive commands [s] (the 50 Hz controller cycle).
        quantum_rad: resolution of ``SteerAngleCmd`` on the bus [rad] (DBC scale 2e-5).
    """

    max_angle_rad: float = MAX_ANGLE_RAD
    max_rate_radps: float = MAX_RATE_RADPS
    sample_time_s: float = 0.02
    quantum_rad: float = 2e-5

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if (isinstance(value, bool) or not isinstance(value, int | float)
                    or not math.isfinite(value) or value <= 0.0):
                raise ValueError(f"SteeringLimits.{f.name} must be a finite positive number, "
                                 f"got {value!r}")
        if self.max_angle_rad > MAX_ANGLE_RAD or self.max_rate_radps > MAX_RATE_RADPS:
            raise ValueError(
                f"SteeringLimits: {math.degrees(self.max_angle_rad):g} deg and "
                f"{math.degrees(self.max_rate_radps):g} deg/s exceed the safety requirement "
                f"of 25 deg and 15 deg/s; limits may only be made tighter")
        # bounded, so that the counts of quanta stay whole numbers a float holds exactly
        if self.sample_time_s > 1.0 or self.quantum_rad < 1e-9:
            raise ValueError(f"SteeringLimits: sample_time_s must be at most 1 s and quantum_rad "
                             f"at least 1e-9 rad, got {self.sample_time_s!r} s and "
                             f"{self.quantum_rad!r} rad")
        if self.max_step_quanta < 1:
            raise ValueError(
                f"SteeringLimits: max_rate_radps * sample_time_s = "
                f"{self.max_rate_radps * self.sample_time_s!r} rad is smaller than one "
                f"quantum_rad = {self.quantum_rad!r} rad; the command could never move")

    # cached: the gate asks for them on every command, and the fields are frozen
    @functools.cached_property
    def max_angle_quanta(self) -> int:
        """Largest admissible |angle| in quanta; ``k * quantum_rad <= max_angle_rad`` holds."""
        return _floor_quanta(self.max_angle_rad, self.quantum_rad)

    @functools.cached_property
    def max_step_quanta(self) -> int:
        """Largest admissible |step| per sample in quanta."""
        return _floor_quanta(self.max_rate_radps * self.sample_time_s, self.quantum_rad)

    @property
    def max_step_rad(self) -> float:
        """Largest admissible |step| per sample after quantisation [rad]."""
        return self.max_step_quanta * self.quantum_rad


class LimitedCommand(NamedTuple):
    """The gated command and why it differs from the request.

    Attributes:
        angle_rad: the command to send [rad], an exact multiple of ``quantum_rad``.
        angle_quanta: the same as an integer count of quanta (the raw wire value).
        angle_clipped: the request was beyond the angle limit.
        rate_clipped: the step from the last command was cut to the rate limit.
        non_finite: the request was NaN, infinite or not a number at all.
        last_sent_repaired: ``last_sent_rad`` was non-finite or out of range and was replaced
            (see the module docstring).
    """

    angle_rad: float
    angle_quanta: int
    angle_clipped: bool
    rate_clipped: bool
    non_finite: bool
    last_sent_repaired: bool


def limit(requested_rad: object, last_sent_rad: object,
          limits: SteeringLimits | None = None, elapsed_s: object = None) -> LimitedCommand:
    """Gate ``requested_rad`` against the angle and rate limits; never raises.

    Args:
        requested_rad: the steering the controller wants [rad, road-wheel angle, left positive].
        last_sent_rad: the angle of the last command frame actually sent [rad].
        limits: the limits; the paper's defaults if omitted.
        elapsed_s: time since that last command was sent [s]; the step allowed is the rate
            times ``min(elapsed_s, sample_time_s)``. None means one full sample; a negative or
            non-finite value allows no step at all.
    """
    lim = SteeringLimits() if limits is None else limits
    q = lim.quantum_rad
    max_q = lim.max_angle_quanta
    step_q = lim.max_step_quanta
    if elapsed_s is not None:
        elapsed = _to_float(elapsed_s)
        if not (math.isfinite(elapsed) and elapsed >= 0.0):
            step_q = 0
        elif elapsed < lim.sample_time_s:
            step_q = min(step_q, _floor_quanta(lim.max_rate_radps * elapsed, q))

    request = _to_float(requested_rad)
    non_finite = not math.isfinite(request)
    last = _to_float(last_sent_rad)
    last_finite = math.isfinite(last)
    # Clamp before dividing so that a huge finite value cannot overflow round().
    last_q_raw = round(_clamp(last / q, -max_q - 1, max_q + 1)) if last_finite else 0
    last_q = _clamp(last_q_raw, -max_q, max_q)

    wanted_q = round(_clamp(request / q, -max_q - 1, max_q + 1)) if not non_finite else 0
    target_q = _clamp(wanted_q, -max_q, max_q)
    out_q = _clamp(target_q, last_q - step_q, last_q + step_q)

    return LimitedCommand(
        angle_rad=out_q * q,
        angle_quanta=out_q,
        angle_clipped=target_q != wanted_q,
        rate_clipped=out_q != target_q,
        non_finite=non_finite,
        last_sent_repaired=(not last_finite) or last_q != last_q_raw,
    )


def _floor_quanta(limit_value: float, quantum: float) -> int:
    """Largest integer k with k * quantum <= limit_value in floating point (the quotient
    rounds either way: 27 * 2e-5 / 2e-5 is 26.999..., and just below 3 * 2e-5 it is 3.0)."""
    k = math.floor(limit_value / quantum)
    while k > 0 and k * quantum > limit_value:
        k -= 1
    while (k + 1) * quantum <= limit_value:
        k += 1
    return k


def _to_float(value: object) -> float:
    """``value`` as a float; NaN for anything that is not a real number (None, str, bool)."""
    if type(value) is float:  # the common case, without the ABC check below
        return value
    # A string such as "0.1" is refused rather than parsed: a command is never text.
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return math.nan
    try:
        return float(value)
    except (TypeError, ValueError, OverflowError):
        return math.nan


def _clamp(value: _Num, low: _Num, high: _Num) -> _Num:
    return low if value < low else high if value > high else value
