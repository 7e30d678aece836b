"""The emulated EPS's states as SteeringStatus reports them, and why it refuses a command.

The EPS command interface (values of the DBC's ActuatorState and ActuatorFault):

* Off: the driver has not engaged (DriverRequest.EngageRequest = 0); the driver holds the wheel
  straight (the wheel goes to zero at the actuator's rate limit), or steers along the route
  where the driver has one (:mod:`plant_emulator.driver`), in Ready too.
* Ready: engaged, but the controller does not request steering (SteerEnable = 0, or nothing yet).
* Active: following the commanded angle.
* HoldOnTimeout: active, and no valid command for more than ``command_timeout_s`` (0.1 s, five
  command cycles, by default): the wheel holds its angle for ``hold_time_s`` (0.2 s) ...
* ReturnToCentre: ... and then returns towards zero at the actuator's rate limit.
  A new valid command resumes Active from either state.
* Fault: the actuator is stuck (an injected fault).
* The driver's hands: from ``driver_override_torque_nm`` of hand torque on, the EPS gives the
  wheel to the driver (Active, HoldOnTimeout and ReturnToCentre drop to Ready, ActuatorFault
  DriverOverride) and refuses enabled commands while the torque lasts. Below it, the torque
  moves the wheel by the angle loop's compliance (:mod:`plant_emulator.actuator`).
"""

from __future__ import annotations

import enum


class ActuatorMode(enum.IntEnum):
    """SteeringStatus.ActuatorState (the DBC's value table)."""

    OFF = 0
    READY = 1
    ACTIVE = 2
    HOLD_ON_TIMEOUT = 3
    RETURN_TO_CENTRE = 4
    FAULT = 5


#: the modes in which the EPS follows (or holds, or centres after) the controller's command
FOLLOWING = frozenset((ActuatorMode.ACTIVE, ActuatorMode.HOLD_ON_TIMEOUT,
                        ActuatorMode.RETURN_TO_CENTRE))


class ActuatorFaultCode(enum.IntEnum):
    """SteeringStatus.ActuatorFault (the DBC's value table)."""

    NONE = 0
    COMMAND_TIMEOUT = 1
    COMMAND_REJECTED = 2
    STUCK = 3
    NOT_ENGAGED = 4
    DRIVER_OVERRIDE = 5


class CommandRejection(enum.Enum):
    """Why the plant refused a SteeringCommand that the codec accepted."""

    NOT_ENGAGED = "not_engaged"
    ACTUATOR_FAULT = "actuator_fault"
    ANGLE_LIMIT = "angle_limit"
    STEP_LIMIT = "step_limit"
    DRIVER_OVERRIDE = "driver_override"
