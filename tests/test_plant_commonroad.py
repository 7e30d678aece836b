"""The plant's vehicle model against an implementation nobody here wrote: the CommonRoad vehicle
models (``commonroad-vehicle-models``, TUM; a test-only dependency), same car, same inputs.

* ST, their linear-tyre single-track model: a small sinusoidal steer (0.1 deg, 0.5 Hz) at 10, 20
  and 30 m/s. Measured: the yaw rates agree within 0.2, 0.4 and 0.9 % of the peak, the sideslip
  angles within 0.2, 2.1 and 2.3 % (the sideslip of this car changes sign near 17.5 m/s, so
  there it is a small difference of large terms).
* STD, their drift model with Pacejka tyres and wheel spin: a 1 deg/s ramp steer at 60 km/h.
  Measured: the lateral accelerations agree within 0.028 g up to 0.9 g, and both level off at
  0.99 g (0.992 g ours, 0.994 g theirs; the tyres' friction is 1.05), though their car coasts and
  slows while ours holds its speed.

The car is their vehicle 2 (BMW 320i). Their tyre stiffness is mu C_S Fz per axle; ours is given
per tyre, so half of that at the static axle load.
"""

from __future__ import annotations

import math

import pytest

vehiclemodels = pytest.importorskip("vehiclemodels")

from vehiclemodels.init_std import init_std  # noqa: E402
from vehiclemodels.parameters_vehicle2 import parameters_vehicle2  # noqa: E402
from vehiclemodels.vehicle_dynamics_st import vehicle_dynamics_st  # noqa: E402
from vehiclemodels.vehicle_dynamics_std import vehicle_dynamics_std  # noqa: E402

from plant_emulator.vehicle import (  # noqa: E402
    G_MPS2,
    RoadParams,
    SpeedHoldParams,
    VehicleParams,
    VehicleState,
    outputs,
    step_rk4,
)

P = parameters_vehicle2()
DT = 0.001


def _our_car() -> tuple[VehicleParams, RoadParams]:
    mu = P.tire.p_dy1
    c_s = -P.tire.p_ky1 / P.tire.p_dy1  # their C_Sf = C_Sr, per unit load
    lf, lr = P.a, P.b
    load_f, load_r = P.m * G_MPS2 * lr / (lf + lr), P.m * G_MPS2 * lf / (lf + lr)
    car = VehicleParams(mass_kg=P.m, yaw_inertia_kgm2=P.I_z, cg_to_front_m=lf, cg_to_rear_m=lr,
                        cg_height_m=P.h_s,
                        cornering_stiffness_front_npr=mu * c_s * load_f / 2,
                        cornering_stiffness_rear_npr=mu * c_s * load_r / 2)
    return car, RoadParams(friction=mu)


def _rk4(f, x, u, dt):
    k1 = f(x, u)
    k2 = f([a + dt / 2 * b for a, b in zip(x, k1, strict=True)], u)
    k3 = f([a + dt / 2 * b for a, b in zip(x, k2, strict=True)], u)
    k4 = f([a + dt * b for a, b in zip(x, k3, strict=True)], u)
    return [a + dt / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
            for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)]


@pytest.mark.parametrize("speed_mps, sideslip_tol", [(10.0, 0.01), (20.0, 0.04), (30.0, 0.04)])
def test_linear_range_agrees_with_commonroad_st(speed_mps, sideslip_tol):
    car, road = _our_car()
    speed = SpeedHoldParams(speed_mps)
    amp, freq = math.radians(0.1), 0.5
    theirs = [0.0, 0.0, 0.0, speed_mps, 0.0, 0.0, 0.0]  # x, y, delta, v, psi, r, beta
    ours = VehicleState(0.0, 0.0, 0.0, speed_mps, 0.0, 0.0)
    err_r = err_b = peak_r = peak_b = 0.0
    for i in range(3000):
        t = i * DT
        steer_rate = amp * 2 * math.pi * freq * math.cos(2 * math.pi * freq * t)
        ours = step_rk4(ours, theirs[2], car, road, speed, DT)  # their steering angle, ours too
        theirs = _rk4(lambda x, u: vehicle_dynamics_st(x, u, P), theirs, [steer_rate, 0.0], DT)
        err_r = max(err_r, abs(ours.yaw_rate_radps - theirs[5]))
        err_b = max(err_b, abs(math.atan2(ours.vy_mps, ours.vx_mps) - theirs[6]))
        peak_r, peak_b = max(peak_r, abs(theirs[5])), max(peak_b, abs(theirs[6]))
    assert err_r / peak_r < 0.015
    assert err_b / peak_b < sideslip_tol


def test_saturation_level_agrees_with_commonroad_std():
    car, road = _our_car()
    v = 16.7
    speed = SpeedHoldParams(v)
    rate = math.radians(1.0)
    theirs = init_std([0.0, 0.0, 0.0, v, 0.0, 0.0, 0.0], P)
    ours = VehicleState(0.0, 0.0, 0.0, v, 0.0, 0.0)
    ay_ours, ay_theirs = [], []
    for i in range(7500):
        steer = theirs[2]
        if i % 100 == 0:
            rates = vehicle_dynamics_std(theirs, [rate, 0.0], P)
            # a_y = v (r + dbeta/dt) for their velocity-frame states
            ay_theirs.append(theirs[3] * (theirs[5] + rates[6]))
            ay_ours.append(outputs(ours, steer, car, road, speed).lat_accel_mps2)
        ours = step_rk4(ours, steer, car, road, speed, DT)
        theirs = _rk4(lambda x, u: vehicle_dynamics_std(x, u, P), theirs, [rate, 0.0], DT)
    for a, b in zip(ay_ours, ay_theirs, strict=True):
        if abs(b) < 0.9 * G_MPS2:
            assert a == pytest.approx(b, abs=0.03 * G_MPS2)
    mu_g = P.tire.p_dy1 * G_MPS2
    assert max(ay_ours) == pytest.approx(max(ay_theirs), rel=0.02)
    assert max(ay_ours) == pytest.approx(mu_g, rel=0.07)
