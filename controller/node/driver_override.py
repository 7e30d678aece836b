"""The driver's override, as openpilot's panda safety code treats it: the driver can always take
the wheel back, and the controller does not take it again by itself.

The brake pedal pressed releases the steering at once; the driver's hand torque releases it once
it has stayed at or above a threshold for a set time (a hand brushing the wheel is not a takeover).
The EPS's own override (SteeringStatus.ActuatorFault DriverOverride while the controller
steered: a production EPS gives the wheel up to a hard pull at once) releases at once too, as a
torque takeover. Released, the controller stays released (STANDBY, the command following the
measured angle) until the driver lets go of the engage request: it engages again only on a new
0 -> 1 edge. The same holds before an engagement: the brake, or the torque held, while the
request is on latches the release, so that a driver holding the wheel is never surprised by the
controller taking it.

:func:`next_override` is pure and runs once per control cycle on the DriverRequest values last
accepted; times are the node's clock [s].
"""

from __future__ import annotations

from typing import NamedTuple

from controller.node.modes import FaultReason


class OverrideState(NamedTuple):
    """Since when the torque is above the threshold [s] (None: it is not), and what released
    the steering (NONE, DRIVER_TORQUE, DRIVER_BRAKE, or ENGAGE_HELD: the request was on when
    the node started), latched until the engage request drops."""

    torque_since_s: float | None = None
    released_by: FaultReason = FaultReason.NONE


def next_override(state: OverrideState, now_s: float, engage_requested: bool,
                  brake_pressed: bool, steer_torque_nm: float, torque_threshold_nm: float,
                  torque_time_s: float, eps_override: bool = False) -> OverrideState:
    """The override state after one cycle at ``now_s`` [s], with the driver's engage request,
    brake pedal and hand torque [N m]; the torque counts from ``torque_threshold_nm`` on (its
    magnitude, either direction) once held ``torque_time_s`` [s]. ``eps_override``: the EPS
    says it gave the wheel to the driver."""
    over = not abs(steer_torque_nm) < torque_threshold_nm  # a torque that is not a number too
    since = state.torque_since_s
    if not over:
        since = None
    elif since is None or not now_s >= since:  # a clock gone back restarts the count
        since = now_s
    if not engage_requested:
        return OverrideState(since)
    if state.released_by is not FaultReason.NONE:
        return OverrideState(since, state.released_by)
    if brake_pressed:
        return OverrideState(since, FaultReason.DRIVER_BRAKE)
    # (within rounding: cycles 20 ms apart add up to 0.1 s only to within an ulp)
    if eps_override or (since is not None and now_s - since >= torque_time_s - 1e-9):
        return OverrideState(since, FaultReason.DRIVER_TORQUE)
    return OverrideState(since)


class DriverRequestState:
    """The driver's request as the node last accepted it (DriverRequest: the engage switch, the
    brake pedal, the hand torque [N m]) and the release latch over it. With
    ``engage_needs_release`` the latch starts set (ENGAGE_HELD): a node started while the
    switch is held engages only on a new press; until the first request the switch counts as
    held."""

    def __init__(self, engage_needs_release: bool) -> None:
        self.engage = False
        self.brake = False
        self.torque_nm = 0.0
        self._heard = False
        self.override = OverrideState(released_by=FaultReason.ENGAGE_HELD
                                      if engage_needs_release else FaultReason.NONE)

    def take(self, engage: bool, brake: bool, torque_nm: float) -> None:
        """An accepted DriverRequest's values."""
        self.engage, self.brake, self.torque_nm = engage, brake, torque_nm
        self._heard = True

    def step(self, now_s: float, torque_threshold_nm: float, torque_time_s: float,
             eps_override: bool) -> FaultReason:
        """One cycle of the latch at ``now_s`` [s] (:func:`next_override`); what released the
        steering (NONE if nothing did)."""
        held = self.engage or not self._heard
        self.override = next_override(self.override, now_s, held, self.brake, self.torque_nm,
                                      torque_threshold_nm, torque_time_s, eps_override)
        return self.override.released_by

    def restart_time_line(self) -> None:
        """Forget the torque's hold time (taken on a clock that stepped back); keep the latch."""
        self.override = OverrideState(None, self.override.released_by)
