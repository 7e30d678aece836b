"""The steering actuator: an electric power steering (EPS) in angle-control mode.

Between the angle target and the road wheel: a dead time (bus reception, EPS processing and the
motor's current loop, quantised to the plant step), then the closed angle loop as a first-order lag
whose output slews at most at the rate limit (the motor's speed limit through the rack), then the
mechanical end stop. One state, ``angle_rad``, carries both the lag and the rate limit:

    d(angle)/dt = clip((target(t - dead_time) - angle) / time_constant, -rate_limit, +rate_limit)

discretised exactly for the lag (``exp(-dt / tau)``) with the per-step change clipped.

Defaults, and where they come from. Autoware's simple planning simulator uses a 0.24 s dead time
and a 0.27 s lag for its (slow, low-cost) research vehicle; openpilot's per-car
``steerActuatorDelay`` values, which lump the whole command-to-response delay of production cars,
are mostly 0.1 to 0.3 s. A production EPS angle loop is faster than the Autoware vehicle: the
defaults here are a 0.05 s dead time (reception, EPS task scheduling and the motor's current
loop) and a 0.08 s lag (a closed-loop bandwidth of 2 Hz), 0.13 s in all, within openpilot's
range. The rate limit of 30 deg/s at the road wheel (about 450 deg/s at the hand wheel with a 15:1
ratio, well within what EPS motors reach) is twice the controller's own 15 deg/s, so the
controller's limit, not the actuator's, binds in normal operation. These are assumptions of this
emulator, not measurements; every scenario can set them.

Faults (for fault-injection tests), from ``fault_at_s`` on:

* ``STUCK``: the rack stops where it is; the EPS detects it and reports it.
* ``OFFSET``: the road wheel sits ``fault_offset_rad`` away from where the angle loop believes it
  is, as after a bad calibration; the angle sensor reports the loop's belief, so the fault is only
  visible through the car's motion.

The driver's hands: a torque on the steering wheel moves the angle loop's equilibrium by
``steer_compliance_radpnm`` per N m (the loop is stiff, not rigid), and from
``driver_override_torque_nm`` on the EPS gives the wheel to the driver: it stops following the
controller (back to Ready) and refuses enabled commands while the torque lasts, as production
EPS do whatever the controller asks. 0.003 rad/N m (0.17 deg at the road wheel) and 3 N m are
assumptions of this emulator, like the rest.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass


class ActuatorFaultMode(enum.Enum):
    """An injected actuator fault."""

    NONE = "none"
    STUCK = "stuck"
    OFFSET = "offset"


@dataclass(frozen=True)
class ActuatorParams:
    """The EPS angle loop and its command interface; angles at the road wheel.

    ``command_angle_limit_rad`` and ``command_rate_limit_radps`` are what the EPS accepts from the
    controller (25 deg, 15 deg/s: the paper's eq. 37); a command beyond them is rejected (the
    rule, on the plant's clock and from which reference: :mod:`plant_emulator.node`).
    ``command_timeout_s``: with no valid command for longer than this while active, the EPS holds
    the wheel for ``hold_time_s`` and then returns it towards zero at its rate limit.
    ``steer_compliance_radpnm`` [rad/(N m)] and ``driver_override_torque_nm`` [N m]: the
    driver's torque, in the module docstring.
    """

    dead_time_s: float = 0.05
    time_constant_s: float = 0.08
    rate_limit_radps: float = math.radians(30.0)
    angle_limit_rad: float = math.radians(25.0)
    command_angle_limit_rad: float = math.radians(25.0)
    command_rate_limit_radps: float = math.radians(15.0)
    command_timeout_s: float = 0.1
    hold_time_s: float = 0.2
    fault: ActuatorFaultMode = ActuatorFaultMode.NONE
    fault_at_s: float = 0.0
    fault_offset_rad: float = 0.0
    steer_compliance_radpnm: float = 0.003
    driver_override_torque_nm: float = 3.0

    def __post_init__(self) -> None:
        non_negative = ("dead_time_s", "time_constant_s", "hold_time_s", "fault_at_s",
                        "steer_compliance_radpnm")
        positive = ("rate_limit_radps", "angle_limit_rad", "command_angle_limit_rad",
                    "command_rate_limit_radps", "command_timeout_s", "driver_override_torque_nm")
        for name in (*non_negative, *positive, "fault_offset_rad"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) \
                    or not math.isfinite(value):
                raise ValueError(f"ActuatorParams.{name} must be a finite number, got {value!r}")
            if name in non_negative and value < 0.0:
                raise ValueError(f"ActuatorParams.{name} must be >= 0, got {value!r}")
            if name in positive and value <= 0.0:
                raise ValueError(f"ActuatorParams.{name} must be > 0, got {value!r}")
        if not isinstance(self.fault, ActuatorFaultMode):
            raise ValueError(f"ActuatorParams.fault must be an ActuatorFaultMode, "
                             f"got {self.fault!r}")

    def dead_time_steps(self, dt_s: float) -> int:
        """The dead time in whole plant steps of ``dt_s`` [s]."""
        return round(self.dead_time_s / dt_s)

    def fault_active(self, mode: ActuatorFaultMode, t_s: float) -> bool:
        return self.fault is mode and t_s >= self.fault_at_s


@dataclass(frozen=True, slots=True)
class ActuatorState:
    """The angle loop's angle [rad] and rate [rad/s], and the targets still in the dead time.

    ``delay_line`` holds the targets of the last ``dead_time_steps`` steps, oldest first.
    """

    angle_rad: float
    rate_radps: float
    delay_line: tuple[float, ...]


def initial_actuator_state(params: ActuatorParams, dt_s: float,
                           angle_rad: float = 0.0) -> ActuatorState:
    """At rest at ``angle_rad``, with the dead time filled with the same target."""
    return ActuatorState(angle_rad, 0.0, (angle_rad,) * params.dead_time_steps(dt_s))


def actuator_step(state: ActuatorState, target_rad: float, params: ActuatorParams,
                  t_s: float, dt_s: float) -> ActuatorState:
    """Advance the actuator from ``t_s`` to ``t_s + dt_s`` [s] with the angle target of ``t_s``."""
    line = state.delay_line
    if line:
        delayed, line = line[0], (*line[1:], target_rad)
    else:
        delayed = target_rad
    if params.fault_active(ActuatorFaultMode.STUCK, t_s):
        return ActuatorState(state.angle_rad, 0.0, line)
    angle = state.angle_rad
    if params.time_constant_s > 0.0:
        lagged = delayed + (angle - delayed) * math.exp(-dt_s / params.time_constant_s)
    else:
        lagged = delayed
    max_step = params.rate_limit_radps * dt_s
    new = angle + min(max(lagged - angle, -max_step), max_step)
    limit = params.angle_limit_rad
    new = min(max(new, -limit), limit)
    return ActuatorState(new, (new - angle) / dt_s, line)


def road_wheel_angle_rad(state: ActuatorState, params: ActuatorParams, t_s: float) -> float:
    """The true road-wheel angle [rad] at ``t_s``: the loop's angle plus an offset fault."""
    if params.fault_active(ActuatorFaultMode.OFFSET, t_s):
        limit = params.angle_limit_rad
        return min(max(state.angle_rad + params.fault_offset_rad, -limit), limit)
    return state.angle_rad
