"""Sensors: the signal values of the plant's DBC frames from the true state.

Each measured signal is ``true + bias + noise_std * N(0, 1)``, then rounded to the signal's DBC
resolution and clipped to its DBC range. The random numbers come from a ``numpy.random.Generator``
that the caller owns and passes in (seeded from :attr:`SensorParams.seed`), and every function
draws the same number of values on every call, whatever the noise levels, so a run with the same
seed repeats exactly and changing one noise level does not reshuffle the others.

Latency: a frame's content is sampled at its cycle time and the frame leaves ``*_latency_s``
later (the node does the scheduling); the pair PosePosition/PoseHeading shares one sample and one
latency.

Default noise levels are those of a production MEMS IMU and wheel-speed sensor, an EPS angle
sensor, and an RTK-GNSS/INS localisation: 0.02 m/s speed, 0.001 rad/s (0.06 deg/s) yaw rate,
0.05 m/s^2 lateral acceleration, 0.0005 rad (0.03 deg) steering angle, 0.02 m position,
0.002 rad (0.11 deg) heading; no bias, no latency.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np

from dbc.codec import VehicleDatabase


@dataclass(frozen=True)
class SensorParams:
    """Noise (one-sigma), bias and latency of each measured signal, and the random seed."""

    speed_noise_mps: float = 0.02
    speed_bias_mps: float = 0.0
    yaw_rate_noise_radps: float = 0.001
    yaw_rate_bias_radps: float = 0.0
    lat_accel_noise_mps2: float = 0.05
    lat_accel_bias_mps2: float = 0.0
    steer_angle_noise_rad: float = 0.0005
    steer_angle_bias_rad: float = 0.0
    steer_rate_noise_radps: float = 0.005
    position_noise_m: float = 0.02
    position_bias_x_m: float = 0.0
    position_bias_y_m: float = 0.0
    heading_noise_rad: float = 0.002
    heading_bias_rad: float = 0.0
    dynamics_latency_s: float = 0.0
    steering_latency_s: float = 0.0
    pose_latency_s: float = 0.0
    driver_latency_s: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "seed":
                if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                    raise ValueError(f"SensorParams.seed must be an integer >= 0, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, int | float) \
                    or not math.isfinite(value):
                raise ValueError(f"SensorParams.{f.name} must be a finite number, got {value!r}")
            if ("noise" in f.name or "latency" in f.name) and value < 0.0:
                raise ValueError(f"SensorParams.{f.name} must be >= 0, got {value!r}")

    def generator(self) -> np.random.Generator:
        """A fresh generator for one run."""
        return np.random.default_rng(self.seed)


@dataclass(frozen=True, slots=True)
class TrueMotion:
    """What the vehicle sensors see: body speeds [m/s], yaw rate [rad/s], the accelerometer's
    lateral specific force [m/s^2], pose in the road-plane frame [m, rad]."""

    vx_mps: float
    yaw_rate_radps: float
    lat_specific_force_mps2: float
    x_m: float
    y_m: float
    yaw_rad: float


def quantise(db: VehicleDatabase, message: str, values: Mapping[str, float]) -> dict[str, float]:
    """Round each value to its signal's DBC resolution and clip it to the signal's range."""
    out: dict[str, float] = {}
    specs = {s.name: s for s in db.spec(message).payload_signals}
    for name, value in values.items():
        s = specs[name]
        q = round(value / s.scale) * s.scale
        out[name] = min(max(q, s.minimum), s.maximum)
    return out


def _noisy(true: float, bias: float, std: float, rng: np.random.Generator) -> float:
    return true + bias + std * float(rng.standard_normal())


def vehicle_dynamics_values(db: VehicleDatabase, truth: TrueMotion, params: SensorParams,
                            rng: np.random.Generator) -> dict[str, float]:
    """VehicleDynamics: speed, yaw rate and the accelerometer's lateral reading.

    LatAccel is the specific force (it includes the bank's gravity component), as the DBC says.
    """
    return quantise(db, "VehicleDynamics", {
        "VehicleSpeed": _noisy(truth.vx_mps, params.speed_bias_mps, params.speed_noise_mps, rng),
        "YawRate": _noisy(truth.yaw_rate_radps, params.yaw_rate_bias_radps,
                          params.yaw_rate_noise_radps, rng),
        "LatAccel": _noisy(truth.lat_specific_force_mps2, params.lat_accel_bias_mps2,
                           params.lat_accel_noise_mps2, rng),
    })


def steering_status_values(db: VehicleDatabase, angle_rad: float, rate_radps: float,
                           actuator_state: int, actuator_fault: int, reject_count: int,
                           params: SensorParams, rng: np.random.Generator) -> dict[str, float]:
    """SteeringStatus: the EPS's angle and rate [rad, rad/s] as its sensor reads them, and its
    interface state, fault code and rejected-command count (modulo 256)."""
    return quantise(db, "SteeringStatus", {
        "ActuatorState": float(actuator_state),
        "SteerAngleMeas": _noisy(angle_rad, params.steer_angle_bias_rad,
                                 params.steer_angle_noise_rad, rng),
        "SteerRateMeas": _noisy(rate_radps, 0.0, params.steer_rate_noise_radps, rng),
        "ActuatorFault": float(actuator_fault),
        "CmdRejectCount": float(reject_count % 256),
    })


POSE_STATUS_VALID = 2


def pose_values(db: VehicleDatabase, truth: TrueMotion, params: SensorParams,
                rng: np.random.Generator) -> tuple[dict[str, float], dict[str, float]]:
    """(PosePosition, PoseHeading) of one localisation sample.

    The heading is wrapped to [0, 2 pi); the reported standard deviations are the configured
    noise levels (the localisation knows its own quality).
    """
    x = _noisy(truth.x_m, params.position_bias_x_m, params.position_noise_m, rng)
    y = _noisy(truth.y_m, params.position_bias_y_m, params.position_noise_m, rng)
    heading = _noisy(truth.yaw_rad, params.heading_bias_rad, params.heading_noise_rad, rng)
    heading_spec = next(s for s in db.spec("PoseHeading").payload_signals
                        if s.name == "PoseHeading")
    wrapped = heading % (2.0 * math.pi)
    # Rounding to the resolution may carry 2 pi - half a step up to the range's top; keep it.
    wrapped = min(round(wrapped / heading_spec.scale) * heading_spec.scale, heading_spec.maximum)
    position = quantise(db, "PosePosition", {"PoseX": x, "PoseY": y})
    heading_frame = quantise(db, "PoseHeading", {
        "PoseStatus": float(POSE_STATUS_VALID),
        "PoseHeading": wrapped,
        "PoseStdDevXY": params.position_noise_m,
        "PoseStdDevHeading": params.heading_noise_rad,
    })
    return position, heading_frame


def driver_request_values(db: VehicleDatabase, engaged: bool, steer_torque_nm: float = 0.0,
                          brake_pressed: bool = False) -> dict[str, float]:
    """DriverRequest: the driver's engage switch, brake pedal and hand torque [N m] (clamped
    to the signal's range, as a saturated torque sensor reads)."""
    spec = next(s for s in db.spec("DriverRequest").payload_signals
                if s.name == "DriverSteerTorque")
    torque = min(max(steer_torque_nm, spec.minimum), spec.maximum)
    return quantise(db, "DriverRequest", {"EngageRequest": 1.0 if engaged else 0.0,
                                          "BrakePressed": 1.0 if brake_pressed else 0.0,
                                          "DriverSteerTorque": torque})
