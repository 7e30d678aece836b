"""A scripted car for the controller node's tests: the frames the plant would send, on schedule.

:class:`ScriptedSender` packs, for one 20 ms control cycle starting at ``t_s``, the frames the
car sends in it, each on its DBC cycle time and with its own time stamp: VehicleDynamics and
SteeringStatus every 10 ms, the PosePosition + PoseHeading pair every 20 ms (PosePosition first,
both with the same E2E counter), DriverRequest every 50 ms. Times are on a 10 ms grid measured
from 0 (the car's clock); the first tick of a cycle carries the pose.

:class:`Faults` says what goes wrong with each message in that cycle:

* ``skip``: the frame is packed (its counter advances, as on a sender whose frames are lost on
  the way) but not returned;
* ``corrupt``: the frame is packed, then one bit of it is flipped (the CRC no longer matches);
* ``freeze``: the previous frame of that message is sent again, counter and bytes unchanged (a
  sender whose alive counter stopped); its counter does not advance. Freeze both pose halves
  together (:data:`POSE`) or their counters part for good.

Frames, positions and angles are in the DBC's units and the reference path's frame: x, y [m],
heading [rad] counter-clockwise from +x, road-wheel angle [rad] left positive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import can
import numpy as np

from controller.law.path import ReferencePath
from dbc.codec import Sender, VehicleDatabase

TICK_S = 0.01
CYCLE_S = 0.02
POSE = frozenset({"PosePosition", "PoseHeading"})
ACTUATOR_READY = 1
ACTUATOR_ACTIVE = 2
POSE_VALID = 2


@dataclass(frozen=True)
class CarState:
    """What the scripted car reports.

    x_m, y_m: centre of gravity in the path frame [m]. heading_rad: yaw of the body x axis from
    +x, counter-clockwise [rad] (any value; wrapped to [0, 2 pi) on the wire). speed_mps [m/s],
    yaw_rate_radps [rad/s], lat_accel_mps2 [m/s^2]. steer_angle_rad: measured road-wheel angle
    [rad]. actuator_state: the DBC's ActuatorState value (1 Ready, 2 Active, 5 Fault, ...).
    engage: DriverRequest.EngageRequest. pose_status: 0 Invalid, 1 Degraded, 2 Valid.
    brake: DriverRequest.BrakePressed. steer_torque_nm: the driver's hand torque [N m].
    actuator_fault: the DBC's ActuatorFault value (5 DriverOverride: the EPS gave up the wheel).
    """

    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    yaw_rate_radps: float = 0.0
    lat_accel_mps2: float = 0.0
    steer_angle_rad: float = 0.0
    actuator_state: int = ACTUATOR_ACTIVE
    engage: bool = True
    pose_status: int = POSE_VALID
    brake: bool = False
    steer_torque_nm: float = 0.0
    actuator_fault: int = 0

    def but(self, **changes: object) -> CarState:
        return replace(self, **changes)


@dataclass(frozen=True)
class Faults:
    """Message names (DBC) to skip, corrupt or freeze in one cycle (see the module docstring)."""

    skip: frozenset[str] = frozenset()
    corrupt: frozenset[str] = frozenset()
    freeze: frozenset[str] = frozenset()


NO_FAULTS = Faults()


def car_on_path(path: ReferencePath, s_m: float, speed_mps: float, *,
                lateral_offset_m: float = 0.0, heading_offset_rad: float = 0.0,
                **state: object) -> CarState:
    """A car at arc length ``s_m`` [m], ``lateral_offset_m`` [m] left of the path, heading along
    it (plus ``heading_offset_rad``), yawing with the path's curvature at ``speed_mps``."""
    p = path.sample(s_m)
    x = p.x_m - math.sin(p.heading_rad) * lateral_offset_m
    y = p.y_m + math.cos(p.heading_rad) * lateral_offset_m
    values: dict[str, object] = {"yaw_rate_radps": speed_mps * p.curvature_1pm,
                                 "lat_accel_mps2": speed_mps**2 * p.curvature_1pm}
    values.update(state)
    return CarState(x, y, p.heading_rad + heading_offset_rad, speed_mps, **values)


def flip_bit(msg: can.Message, bit: int) -> can.Message:
    """A copy of ``msg`` with data bit ``bit`` (0 = LSB of byte 0) inverted."""
    data = bytearray(msg.data)
    data[bit // 8] ^= 1 << (bit % 8)
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                       data=bytes(data), dlc=msg.dlc, timestamp=msg.timestamp,
                       channel=msg.channel)


class ScriptedSender:
    """Packs the car's frames of one control cycle (see the module docstring).

    position_noise_m, heading_noise_rad: standard deviations of white Gaussian noise added to the
    pose [m, rad], from a generator seeded with ``seed`` (so a run is repeatable).
    corrupt_bit: the data bit :class:`Faults` ``corrupt`` flips (default: inside byte 2, a
    payload byte of every message).
    """

    def __init__(self, db: VehicleDatabase, *, position_noise_m: float = 0.0,
                 heading_noise_rad: float = 0.0, seed: int = 0, corrupt_bit: int = 20,
                 channel: str | None = None) -> None:
        self.tx = Sender(db, channel=channel)
        self.position_noise_m = position_noise_m
        self.heading_noise_rad = heading_noise_rad
        self.corrupt_bit = corrupt_bit
        self._rng = np.random.default_rng(seed)
        self._last: dict[str, can.Message] = {}

    def cycle(self, t_s: float, car: CarState, faults: Faults = NO_FAULTS) -> list[can.Message]:
        """The frames of the cycle [t_s, t_s + 20 ms), in sending order; ``t_s`` [s] on the
        10 ms grid."""
        ms = round(t_s * 1000.0)
        if abs(ms - t_s * 1000.0) > 1e-6 or ms % 10:
            raise ValueError(f"t_s must lie on the 10 ms grid, got {t_s!r}")
        return self.tick(ms, car, faults) + self.tick(ms + 10, car, faults)

    def tick(self, t_ms: int, car: CarState, faults: Faults = NO_FAULTS) -> list[can.Message]:
        """The frames due at ``t_ms`` [ms], a multiple of 10."""
        t = t_ms / 1000.0
        due: list[tuple[str, dict[str, float]]] = [
            ("VehicleDynamics", {"VehicleSpeed": car.speed_mps, "YawRate": car.yaw_rate_radps,
                                 "LatAccel": car.lat_accel_mps2}),
            ("SteeringStatus", {"ActuatorState": car.actuator_state,
                                "SteerAngleMeas": car.steer_angle_rad, "SteerRateMeas": 0.0,
                                "ActuatorFault": car.actuator_fault, "CmdRejectCount": 0}),
        ]
        if t_ms % 20 == 0:
            x = car.x_m + self._rng.normal(0.0, self.position_noise_m)
            y = car.y_m + self._rng.normal(0.0, self.position_noise_m)
            psi = (car.heading_rad + self._rng.normal(0.0, self.heading_noise_rad)) % math.tau
            due += [("PosePosition", {"PoseX": x, "PoseY": y}),
                    ("PoseHeading", {"PoseStatus": car.pose_status, "PoseHeading": psi,
                                     "PoseStdDevXY": 0.03, "PoseStdDevHeading": 0.003})]
        if t_ms % 50 == 0:
            due.append(("DriverRequest", {"EngageRequest": int(car.engage),
                                          "BrakePressed": int(car.brake),
                                          "DriverSteerTorque": car.steer_torque_nm}))
        frames = []
        for name, values in due:
            frame = self._frame(name, values, t, faults)
            if frame is not None:
                frames.append(frame)
        return frames

    def _frame(self, name: str, values: dict[str, float], t: float,
               faults: Faults) -> can.Message | None:
        if name in faults.freeze and name in self._last:
            old = self._last[name]
            return can.Message(arbitration_id=old.arbitration_id, is_extended_id=False,
                               data=old.data, dlc=old.dlc, timestamp=t, channel=old.channel)
        frame = self.tx.pack(name, values, timestamp=t)
        self._last[name] = frame
        if name in faults.skip:
            return None
        if name in faults.corrupt:
            return flip_bit(frame, self.corrupt_bit)
        return frame
