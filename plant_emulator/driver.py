"""The emulated driver: the engage switch, the speed hold's set point, and what the driver's hands
and feet do on a schedule.

The driver engages at ``engage_at_s`` and keeps the switch on until ``disengage_at_s`` (never, if
None). :class:`DriverEvent` intervals lay actions over that: a torque on the steering wheel
(``steer_torque_nm``, counter-clockwise positive, as the EPS torque sensor reports it), the brake
pedal pressed (``brake``), or the engage switch let go for a while (``engage_request = false``:
pressed again when the event ends, which a controller that released on an override needs as a
new engage edge). Events may overlap: torques add, the brake is pressed while any brake event
lasts, the switch is off while any release event lasts.

Where the EPS does not follow the controller (Off, Ready), the driver's hands steer: straight
ahead by default, or along a route (``route_x_m``, ``route_y_m``: a polyline in the road-plane
frame) by :class:`RouteFollower`, a pure-pursuit driver who aims at the point of the route
``route_preview_s`` of travel ahead, as a human looks ahead along the lane (a shadow-mode run
compares the controller's plan with this driver's steering).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

from plant_emulator.value_checks import require_finite
from plant_emulator.vehicle import MIN_SLIP_SPEED_MPS


@dataclass(frozen=True)
class DriverEvent:
    """One action of the driver over ``[at_s, at_s + duration_s)`` [s]; exactly one of: a hand
    torque ``steer_torque_nm`` [N m] (non-zero), ``brake`` (True), or ``engage_request`` False
    (the switch let go). ``brake_decel_mps2`` [m/s^2] is how hard a brake event asks to brake
    (the plant's brake delivers at most what its tyres give:
    :class:`plant_emulator.vehicle.SpeedHoldParams`)."""

    at_s: float
    duration_s: float
    steer_torque_nm: float = 0.0
    brake: bool = False
    engage_request: bool = True
    brake_decel_mps2: float = 3.0

    def __post_init__(self) -> None:
        require_finite(self, ("at_s", "duration_s", "steer_torque_nm", "brake_decel_mps2"))
        if self.at_s < 0.0 or self.duration_s <= 0.0:
            raise ValueError(f"DriverEvent: at_s must be >= 0 and duration_s > 0, got "
                             f"{self.at_s!r}, {self.duration_s!r}")
        if not isinstance(self.brake, bool) or not isinstance(self.engage_request, bool):
            raise ValueError("DriverEvent: brake and engage_request must be true or false")
        actions = (self.steer_torque_nm != 0.0) + self.brake + (not self.engage_request)
        if actions != 1:
            raise ValueError("DriverEvent: give exactly one action: steer_torque_nm (non-zero), "
                             "brake = true or engage_request = false")
        if self.brake_decel_mps2 <= 0.0:
            raise ValueError(f"DriverEvent.brake_decel_mps2 must be > 0, "
                             f"got {self.brake_decel_mps2!r}")

    def active(self, t_s: float) -> bool:
        return self.at_s <= t_s < self.at_s + self.duration_s

    @property
    def kind(self) -> str:
        """"steer_torque", "brake" or "engage_release"."""
        if self.brake:
            return "brake"
        return "engage_release" if not self.engage_request else "steer_torque"


@dataclass(frozen=True)
class DriverParams:
    """The driver: the engage switch's schedule [s], the speed hold, and scheduled actions.

    The engage request is set from ``engage_at_s`` until ``disengage_at_s`` (never, if None),
    except while an ``engage_request = false`` event lasts. ``speed_mps`` is the speed-hold set
    point [m/s]; None holds the initial speed.
    """

    engage_at_s: float = 0.5
    disengage_at_s: float | None = None
    speed_mps: float | None = None
    speed_loop_bandwidth_radps: float = 1.0
    events: tuple[DriverEvent, ...] = ()
    route_x_m: tuple[float, ...] = ()
    route_y_m: tuple[float, ...] = ()
    route_preview_s: float = 1.0

    def __post_init__(self) -> None:
        names = ["engage_at_s", "speed_loop_bandwidth_radps"]
        names += [n for n in ("disengage_at_s", "speed_mps") if getattr(self, n) is not None]
        require_finite(self, tuple(names))
        if self.engage_at_s < 0.0 or self.speed_loop_bandwidth_radps <= 0.0:
            raise ValueError("DriverParams: engage_at_s must be >= 0 and "
                             "speed_loop_bandwidth_radps > 0")
        if self.speed_mps is not None and self.speed_mps < MIN_SLIP_SPEED_MPS:
            raise ValueError(f"DriverParams.speed_mps must be >= {MIN_SLIP_SPEED_MPS} m/s, "
                             f"got {self.speed_mps!r}")
        if not isinstance(self.events, tuple) or \
                not all(isinstance(e, DriverEvent) for e in self.events):
            raise ValueError("DriverParams.events must be a tuple of DriverEvent")
        require_finite(self, ("route_preview_s",))
        if not 0.1 <= self.route_preview_s <= 10.0:
            raise ValueError(f"DriverParams.route_preview_s must be in [0.1, 10] s, "
                             f"got {self.route_preview_s!r}")
        xs, ys = self.route_x_m, self.route_y_m
        if not isinstance(xs, tuple) or not isinstance(ys, tuple) or len(xs) != len(ys) \
                or len(xs) == 1:
            raise ValueError("DriverParams.route_x_m and route_y_m must be tuples of one "
                             "length, none or at least two points")
        if not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                   for v in (*xs, *ys)):
            raise ValueError("DriverParams.route_x_m and route_y_m must be finite numbers")

    def engaged(self, t_s: float) -> bool:
        """Whether the driver requests automatic steering at time ``t_s`` [s]."""
        if t_s < self.engage_at_s:
            return False
        if self.disengage_at_s is not None and t_s >= self.disengage_at_s:
            return False
        return not any(not e.engage_request and e.active(t_s) for e in self.events)

    def steer_torque_nm(self, t_s: float) -> float:
        """The driver's hand torque on the steering wheel at ``t_s`` [N m, left positive]."""
        return sum((e.steer_torque_nm for e in self.events if e.active(t_s)), 0.0)

    def brake_decel_mps2(self, t_s: float) -> float:
        """How hard the driver brakes at ``t_s`` [m/s^2]; 0 with the pedal released."""
        return max((e.brake_decel_mps2 for e in self.events if e.brake and e.active(t_s)),
                   default=0.0)


class RouteFollower:
    """The driver's hands on a route: pure pursuit from the centre of gravity.

    Each call finds the route's vertex nearest the car (searching from the last one, so a
    call costs a few steps), the point ``preview_s`` of travel further along the route (at
    least ``MIN_LOOKAHEAD_M``), and the road-wheel angle of the circle through the car and that
    point, tangent to the car's heading: atan(2 L sin(alpha) / l_d), with alpha the point's
    bearing from the heading and l_d its distance. Clamped to ``limit_rad``.
    """

    MIN_LOOKAHEAD_M = 4.0

    def __init__(self, x_m: tuple[float, ...], y_m: tuple[float, ...], wheelbase_m: float,
                 preview_s: float, limit_rad: float) -> None:
        self._x, self._y = x_m, y_m
        s = [0.0]
        for i in range(1, len(x_m)):
            s.append(s[-1] + math.hypot(x_m[i] - x_m[i - 1], y_m[i] - y_m[i - 1]))
        self._s = s
        self._wheelbase_m = wheelbase_m
        self._preview_s = preview_s
        self._limit_rad = limit_rad
        self._hint = 0

    def _dist2(self, i: int, x: float, y: float) -> float:
        return (self._x[i] - x) ** 2 + (self._y[i] - y) ** 2

    def wheel_angle_rad(self, x_m: float, y_m: float, yaw_rad: float, speed_mps: float) -> float:
        """The road-wheel angle [rad, left positive] the driver steers at this pose and speed."""
        i, last = self._hint, len(self._x) - 1
        while i < last and self._dist2(i + 1, x_m, y_m) <= self._dist2(i, x_m, y_m):
            i += 1
        while i > 0 and self._dist2(i - 1, x_m, y_m) < self._dist2(i, x_m, y_m):
            i -= 1
        self._hint = i
        lookahead = max(self.MIN_LOOKAHEAD_M, speed_mps * self._preview_s)
        j = min(bisect.bisect_left(self._s, self._s[i] + lookahead), last)
        dx, dy = self._x[j] - x_m, self._y[j] - y_m
        distance = math.hypot(dx, dy)
        if distance < 1e-6:
            return 0.0
        alpha = math.atan2(dy, dx) - yaw_rad
        angle = math.atan2(2.0 * self._wheelbase_m * math.sin(alpha), distance)
        return min(max(angle, -self._limit_rad), self._limit_rad)
