"""The steering actuator as the node sees it: what the EPS says of itself in SteeringStatus,
whether it follows the controller's commands or refuses them, and the dead time the steering law
has learnt of it (logged as it moves)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

_log = logging.getLogger(__name__)

#: SteeringStatus.ActuatorState values the node acts on
STATE_READY = 1
STATE_ACTIVE = 2
STATE_FAULT = 5
#: SteeringStatus.ActuatorFault: the EPS gave the wheel to the driver's hands
FAULT_DRIVER_OVERRIDE = 5


@dataclass(frozen=True, slots=True)
class EpsStatus:
    """ActuatorState and ActuatorFault of the latest SteeringStatus (0, 0 before the first:
    Off, no fault)."""

    state: int = 0
    fault: int = 0

    @property
    def faulted(self) -> bool:
        return self.state == STATE_FAULT

    @property
    def ready(self) -> bool:
        """Ready or Active: it follows a command once enabled, or does already."""
        return self.state in (STATE_READY, STATE_ACTIVE)

    @property
    def active(self) -> bool:
        return self.state == STATE_ACTIVE

    @property
    def gave_way_to_driver(self) -> bool:
        """The EPS's own override: back to Ready, the driver's hands its reason."""
        return self.state == STATE_READY and self.fault == FAULT_DRIVER_OVERRIDE


class EpsActivation:
    """Whether an EPS refuses the commands it is sent: the node has steered for
    ``timeout_s`` [s] with it Ready rather than Active (its own checks, a wheel angle it reads
    otherwise than it reports), not having given way to the driver."""

    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        self._since_s: float | None = None

    def refusing(self, now_s: float, steering: bool, eps: EpsStatus) -> bool:
        """Take a cycle at ``now_s`` [s]; True once the EPS has refused for the timeout."""
        if not steering or eps.active or eps.gave_way_to_driver:
            self._since_s = None
            return False
        if self._since_s is None:
            self._since_s = now_s
            return False
        return now_s - self._since_s >= self.timeout_s - 1e-9

    def reset(self) -> None:
        """Forget when it began (a clock that stepped back)."""
        self._since_s = None


def follows(steering: bool, eps: EpsStatus, driver_torque_nm: float,
            torque_threshold_nm: float) -> bool:
    """Whether the actuator follows the commands: the node steering, the EPS active and no
    hand torque on the wheel at or above the override threshold [N m]."""
    return steering and eps.active and abs(driver_torque_nm) < torque_threshold_nm


class DeadTimeLog:
    """Logs the dead time [s] the law compensates once it has moved by 10 ms or more since it
    was last logged (the online estimate learning the EPS), against the belief [s]."""

    STEP_S = 0.01

    def __init__(self, dead_time_s: float, belief_s: float) -> None:
        self._logged_s = dead_time_s
        self._belief_s = belief_s

    def __call__(self, dead_time_s: float) -> float:
        """Take the dead time now; returns it."""
        if abs(dead_time_s - self._logged_s) >= self.STEP_S - 1e-9:
            _log.info("actuator dead time now %.0f ms (the [actuator] belief: %.0f ms)",
                      1e3 * dead_time_s, 1e3 * self._belief_s)
            self._logged_s = dead_time_s
        return dead_time_s
