"""Sensors: DBC quantisation and ranges, seeded noise, bias, heading wrap."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dbc.codec import Sender, load_database
from plant_emulator.sensors import (
    SensorParams,
    TrueMotion,
    pose_values,
    quantise,
    steering_status_values,
    vehicle_dynamics_values,
)

DB = load_database()
QUIET = SensorParams(speed_noise_mps=0.0, yaw_rate_noise_radps=0.0, lat_accel_noise_mps2=0.0,
                     steer_angle_noise_rad=0.0, steer_rate_noise_radps=0.0,
                     position_noise_m=0.0, heading_noise_rad=0.0)
MOTION = TrueMotion(vx_mps=16.6789, yaw_rate_radps=0.123456, lat_specific_force_mps2=2.34567,
                    x_m=123.456789, y_m=-3.210987, yaw_rad=-0.3)


def test_noise_free_values_are_the_truth_rounded_to_the_dbc_resolution():
    rng = np.random.default_rng(0)
    dyn = vehicle_dynamics_values(DB, MOTION, QUIET, rng)
    assert dyn == {"VehicleSpeed": pytest.approx(16.68), "YawRate": pytest.approx(0.1235),
                   "LatAccel": pytest.approx(2.346)}
    position, heading = pose_values(DB, MOTION, QUIET, rng)
    assert position == {"PoseX": pytest.approx(123.46), "PoseY": pytest.approx(-3.21)}
    # -0.3 rad wraps into [0, 2 pi).
    assert heading["PoseHeading"] == pytest.approx(round((2 * math.pi - 0.3) / 1e-4) * 1e-4)
    assert heading["PoseStatus"] == 2
    # Every value packs: it is on the grid and inside the DBC range.
    tx = Sender(DB)
    tx.pack("VehicleDynamics", dyn)
    tx.pack("PosePosition", position)
    tx.pack("PoseHeading", heading)


def test_values_outside_the_dbc_range_are_clipped():
    wild = TrueMotion(vx_mps=150.0, yaw_rate_radps=-9.0, lat_specific_force_mps2=45.0,
                      x_m=1e6, y_m=-1e6, yaw_rad=2 * math.pi - 1e-9)
    rng = np.random.default_rng(0)
    dyn = vehicle_dynamics_values(DB, wild, QUIET, rng)
    assert dyn == {"VehicleSpeed": 100.0, "YawRate": -3.0, "LatAccel": 30.0}
    position, heading = pose_values(DB, wild, QUIET, rng)
    assert position == {"PoseX": 80000.0, "PoseY": -80000.0}
    assert 0.0 <= heading["PoseHeading"] <= 6.2832
    steer = steering_status_values(DB, 0.9, 5.0, 2, 0, 300, QUIET, rng)
    assert steer["SteerAngleMeas"] == 0.6 and steer["SteerRateMeas"] == 3.0
    assert steer["CmdRejectCount"] == 300 % 256
    Sender(DB).pack("SteeringStatus", steer)


def test_same_seed_same_values_and_noise_has_the_configured_statistics():
    params = SensorParams(yaw_rate_noise_radps=0.01, yaw_rate_bias_radps=0.002, seed=7)

    def draw(p):
        rng = p.generator()
        return [vehicle_dynamics_values(DB, MOTION, p, rng)["YawRate"] for _ in range(4000)]

    first, again = draw(params), draw(params)
    assert first == again
    err = np.array(first) - MOTION.yaw_rate_radps
    assert err.mean() == pytest.approx(0.002, abs=0.001)
    assert err.std() == pytest.approx(0.01, rel=0.05)
    assert draw(SensorParams(yaw_rate_noise_radps=0.01, seed=8)) != first


def test_changing_one_noise_level_leaves_the_other_signals_noise_alone():
    """Every call draws the same numbers whatever the levels, so the sequences stay aligned."""
    a = SensorParams(seed=3)
    b = SensorParams(seed=3, speed_noise_mps=0.0)
    ra, rb = a.generator(), b.generator()
    for _ in range(50):
        va, vb = vehicle_dynamics_values(DB, MOTION, a, ra), vehicle_dynamics_values(
            DB, MOTION, b, rb)
        assert va["YawRate"] == vb["YawRate"] and va["LatAccel"] == vb["LatAccel"]


def test_quantise_rounds_to_the_signal_scale():
    q = quantise(DB, "SteeringStatus", {"SteerAngleMeas": 0.123456789})
    assert q["SteerAngleMeas"] == pytest.approx(0.12346, abs=1e-12)


@pytest.mark.parametrize("field, value", [("speed_noise_mps", -0.1),
                                          ("pose_latency_s", -1.0),
                                          ("heading_bias_rad", float("nan")),
                                          ("seed", -1), ("seed", 1.5)])
def test_bad_sensor_parameters_are_refused_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        SensorParams(**{field: value})
