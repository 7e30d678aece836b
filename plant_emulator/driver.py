"""The emulated driver: the engage switch, the speed hold's set point, and what the driver's hands
and feet do on a schedule.

The driver engages at ``engage_at_s`` and keeps the switch on until ``disengage_at_s`` (never, if
None). :class:`DriverEvent` intervals lay actions over that: a torque on the steering wheel
(``steer_torque_nm``, counter-clockwise positive, as the EPS torque sensor reports it), the brake
pedal pressed (``brake``), or the engage switch let go for a while (``engage_request = false``:
pressed again when the event ends, which a controller that released on an override needs as a
new engage edge). Events may overlap: torques add, the brake is pressed while any brake event
lasts, the switch is off while any release event lasts.
"""

from __future__ import annotations

from dataclasses import dataclass

from plant_emulator.value_checks import require_finite
from plant_emulator.vehicle import MIN_SLIP_SPEED_MPS


@dataclass(frozen=True)
class DriverEvent:
    """One action of the driver over ``[at_s, at_s + duration_s)`` [s]; exactly one of: a hand
    torque ``steer_torque_nm`` [N m] (non-zero), ``brake`` (True), or ``engage_request`` False
    (the switch let go). ``brake_decel_mps2`` [m/s^2] is how hard a brake event brakes."""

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
