"""The car's true state, for the harness.

Ground truth never goes on the vehicle bus. In the same process it is :meth:`PlantNode.ground_truth`
and :meth:`PlantNode.pop_truth_samples`; across processes the shells write it to a side channel
(:func:`plant_emulator.truth_sink.open_truth_sink`): a JSON-lines file, or JSON datagrams to a
unicast UDP address, one JSON object per sample with the fields of :class:`GroundTruth`, every
``truth_period_s`` (10 ms).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class GroundTruth:
    """The true state of the car at ``time_s`` [s], for the harness; never on the vehicle bus.

    Pose in the road-plane frame (``yaw_rad`` unwrapped, counter-clockwise from X), body-frame
    velocities, ``lat_accel_mps2`` the kinematic lateral acceleration dvy/dt + vx r (the paper's
    a_y), ``lat_specific_force_mps2`` what the accelerometer reads (equal on a flat road),
    ``steer_angle_rad`` the true road-wheel angle, ``steer_angle_loop_rad`` the EPS's own angle
    (they differ under an offset fault), ``command_angle_rad`` the last accepted command, slip
    angles and lateral forces per axle, ``friction_use_*`` = |Fy| / (mu Fz) per axle.
    """

    time_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    vy_mps: float
    yaw_rate_radps: float
    lat_accel_mps2: float
    lat_specific_force_mps2: float
    long_accel_mps2: float
    steer_angle_rad: float
    steer_angle_loop_rad: float
    steer_rate_radps: float
    command_angle_rad: float
    actuator_state: int
    actuator_fault: int
    engaged: bool
    slip_front_rad: float
    slip_rear_rad: float
    lateral_force_front_n: float
    lateral_force_rear_n: float
    friction_use_front: float
    friction_use_rear: float

    def to_json(self) -> str:
        return json.dumps(asdict(self), separators=(",", ":"))
