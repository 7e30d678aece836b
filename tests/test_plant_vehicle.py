"""The plant's vehicle model: linear range, saturation, bank, loads (issue 5)."""

from __future__ import annotations

import math

import pytest
from scipy.integrate import solve_ivp

from plant_emulator.vehicle import (
    G_MPS2,
    RoadParams,
    SpeedHoldParams,
    VehicleParams,
    VehicleState,
    derivative,
    outputs,
    step_rk4,
)

CAR = VehicleParams()
DT = 0.001


def _simulate(car, road, speed, steer_of_t, duration_s, y0=None):
    """(times, states, outputs) every step, with the road-wheel angle steer_of_t(t)."""
    s = y0 or VehicleState(0.0, 0.0, 0.0, speed.setpoint_mps, 0.0, 0.0)
    times, states, outs = [], [], []
    for i in range(round(duration_s / DT) + 1):
        t = i * DT
        d = steer_of_t(t)
        times.append(t)
        states.append(s)
        outs.append(outputs(s, d, car, road, speed))
        s = step_rk4(s, d, car, road, speed, DT)
    return times, states, outs


@pytest.mark.parametrize("speed_mps", [10.0, 16.7, 22.2, 35.0])
def test_linear_range_matches_linear_bicycle_steady_state(speed_mps):
    """Steady yaw-rate gain and sideslip within 2 % of Rajamani's closed forms (eqs. 3.12-3.16),
    with the per-tyre stiffness doubled per axle."""
    # a_y below 0.005 g: the brush tyre is linear to 0.2 %, which matters for the sideslip near
    # the speed where it changes sign (24.8 m/s for this car), a difference of large terms.
    steer = math.radians(0.02)
    road = RoadParams(friction=1.0)
    _, states, _ = _simulate(CAR, road, SpeedHoldParams(speed_mps), lambda t: steer, 6.0)
    s = states[-1]
    m, lf, lr, L = CAR.mass_kg, CAR.cg_to_front_m, CAR.cg_to_rear_m, CAR.wheelbase_m
    cf, cr = CAR.cornering_stiffness_front_npr, CAR.cornering_stiffness_rear_npr
    vx = s.vx_mps
    kv = lr * m / (2 * cf * L) - lf * m / (2 * cr * L)
    yaw_gain = vx / (L + kv * vx**2)
    curvature_per_rad = yaw_gain / vx  # kappa / delta
    sideslip_gain = (lr - lf * m * vx**2 / (2 * cr * L)) * curvature_per_rad
    assert s.yaw_rate_radps / steer == pytest.approx(yaw_gain, rel=0.02)
    assert (s.vy_mps / vx) / steer == pytest.approx(sideslip_gain, rel=0.02)
    # ... and it is a steady state, not a snapshot of a transient.
    rates = derivative(s, steer, CAR, road, SpeedHoldParams(speed_mps))
    assert abs(rates.yaw_rate_radps) < 1e-6 and abs(rates.vy_mps) < 1e-6


@pytest.mark.parametrize("mu", [1.0, 0.4])
def test_ramp_steer_lateral_acceleration_levels_off_at_mu_g(mu):
    """A slow ramp steer (1 deg/s to 14 deg at 60 km/h) saturates the tyres: |a_y| rises to
    about mu g, never above it, and stays there while the steering keeps growing."""
    road = RoadParams(friction=mu)
    _, _, outs = _simulate(CAR, road, SpeedHoldParams(16.7),
                           lambda t: math.radians(1.0) * t, 14.0)
    ay = [abs(o.lat_accel_mps2) for o in outs]
    peak = max(ay)
    assert peak <= 1.02 * mu * G_MPS2
    assert peak >= 0.9 * mu * G_MPS2
    # The last third of the ramp adds 4.7 deg of steering, the acceleration hardly moves.
    tail = ay[len(ay) * 2 // 3:]
    assert max(tail) - min(tail) < 0.05 * mu * G_MPS2


def test_low_friction_never_exceeds_04g():
    """mu = 0.4, a fast sinusoidal steer far beyond the limit: |a_y| stays at about 0.4 g."""
    road = RoadParams(friction=0.4)
    _, _, outs = _simulate(CAR, road, SpeedHoldParams(22.2),
                           lambda t: math.radians(6.0) * math.sin(2 * math.pi * 0.5 * t), 6.0)
    assert max(abs(o.lat_specific_force_mps2) for o in outs) <= 0.4 * G_MPS2 * 1.001
    assert max(abs(o.lat_accel_mps2) for o in outs) <= 0.4 * G_MPS2 * 1.05


def test_bank_zero_steering_drifts_down_the_slope_as_predicted():
    """tan(phi) = 0.1, zero steering: at once the car accelerates down the slope at g sin(phi)
    (no tyre force yet, the accelerometer reads zero); then it drifts and turns downhill along
    the prediction of the same equations with linear tyres, within 3 %."""
    phi = math.atan(0.1)
    road = RoadParams(friction=1.0, bank_angle_rad=phi)
    speed = SpeedHoldParams(16.7)
    s0 = VehicleState(0.0, 0.0, 0.0, 16.7, 0.0, 0.0)
    out0 = outputs(s0, 0.0, CAR, road, speed)
    assert out0.lat_accel_mps2 == pytest.approx(-G_MPS2 * math.sin(phi), rel=1e-12)
    assert out0.lat_specific_force_mps2 == 0.0
    assert out0.normal_load_front_n + out0.normal_load_rear_n == pytest.approx(
        CAR.mass_kg * G_MPS2 * math.cos(phi), rel=1e-12)

    times, states, _ = _simulate(CAR, road, speed, lambda t: 0.0, 3.0)
    m, iz, lf, lr = CAR.mass_kg, CAR.yaw_inertia_kgm2, CAR.cg_to_front_m, CAR.cg_to_rear_m
    cf, cr, v = CAR.front_axle_stiffness_npr, CAR.rear_axle_stiffness_npr, 16.7

    def linear(t, x):
        _, _, psi, vy, r = x
        fyf, fyr = cf * -(vy + lf * r) / v, cr * -(vy - lr * r) / v
        return [v * math.cos(psi) - vy * math.sin(psi), v * math.sin(psi) + vy * math.cos(psi),
                r, -v * r + (fyf + fyr) / m - G_MPS2 * math.sin(phi) * math.cos(psi),
                (lf * fyf - lr * fyr) / iz]

    ref = solve_ivp(linear, (0.0, 3.0), [0, 0, 0, 0, 0], rtol=1e-10, atol=1e-12,
                    dense_output=True)
    for t_check in (1.0, 2.0, 3.0):
        s = states[round(t_check / DT)]
        _, y_ref, _, vy_ref, r_ref = ref.sol(t_check)
        assert s.y_m < 0.0 and s.yaw_rate_radps < 0.0  # down the slope, turning downhill
        assert s.y_m == pytest.approx(y_ref, rel=0.03)
        assert s.vy_mps == pytest.approx(vy_ref, rel=0.03)
        assert s.yaw_rate_radps == pytest.approx(r_ref, rel=0.03)
    assert times[-1] == pytest.approx(3.0)


def test_bank_accelerometer_includes_gravity_component():
    """Steady on the bank, the accelerometer (specific force) differs from the kinematic
    lateral acceleration by g sin(phi) cos(psi)."""
    phi = math.atan(0.1)
    road = RoadParams(friction=1.0, bank_angle_rad=phi)
    s = VehicleState(0.0, 0.0, 0.3, 20.0, -0.1, 0.05)
    o = outputs(s, math.radians(1.0), CAR, road, SpeedHoldParams(20.0))
    assert o.lat_specific_force_mps2 - o.lat_accel_mps2 == pytest.approx(
        G_MPS2 * math.sin(phi) * math.cos(0.3), rel=1e-12)


def test_axle_loads_static_split_and_longitudinal_transfer():
    """Static loads split by lr/L and lf/L; a drive force moves h Fx / L to the rear."""
    road = RoadParams()
    still = outputs(VehicleState(0, 0, 0, 20.0, 0, 0), 0.0, CAR, road, SpeedHoldParams(20.0))
    w = CAR.mass_kg * G_MPS2
    assert still.drive_force_n == 0.0
    assert still.normal_load_front_n == pytest.approx(w * CAR.cg_to_rear_m / CAR.wheelbase_m)
    assert still.normal_load_rear_n == pytest.approx(w * CAR.cg_to_front_m / CAR.wheelbase_m)
    # 2 m/s below the set point: the speed loop pulls.
    pulling = outputs(VehicleState(0, 0, 0, 18.0, 0, 0), 0.0, CAR, road, SpeedHoldParams(20.0))
    fx = pulling.drive_force_n
    assert fx > 0.0
    transfer = CAR.cg_height_m * fx / CAR.wheelbase_m
    assert pulling.normal_load_rear_n - still.normal_load_rear_n == pytest.approx(transfer)
    assert still.normal_load_front_n - pulling.normal_load_front_n == pytest.approx(transfer)
    # The drive force takes its share of the rear's friction (friction circle).
    assert pulling.force_limit_rear_n == pytest.approx(
        math.sqrt((road.friction * pulling.normal_load_rear_n) ** 2 - fx**2))


def test_speed_hold_returns_to_set_point():
    """The longitudinal loop brings a car 2 m/s slow back to its set point."""
    s = VehicleState(0, 0, 0, 14.7, 0, 0)
    speed = SpeedHoldParams(16.7)
    for _ in range(10000):
        s = step_rk4(s, 0.0, CAR, RoadParams(), speed, DT)
    assert s.vx_mps == pytest.approx(16.7, abs=0.02)


def test_lighter_car_has_higher_yaw_gain():
    """The paper's 1100 kg car (the controller assumes 1412 kg) is less understeering."""
    light = VehicleParams(mass_kg=1100.0)
    steer = math.radians(0.1)
    gains = []
    for car in (CAR, light):
        _, states, _ = _simulate(car, RoadParams(), SpeedHoldParams(22.2), lambda t: steer, 5.0)
        gains.append(states[-1].yaw_rate_radps / steer)
    assert gains[1] > gains[0] * 1.03


@pytest.mark.parametrize("field, value", [("mass_kg", 0.0), ("yaw_inertia_kgm2", -1.0),
                                          ("cg_to_front_m", float("nan")),
                                          ("cornering_stiffness_rear_npr", True)])
def test_bad_vehicle_parameters_are_refused_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        VehicleParams(**{field: value})


def test_bad_road_parameters_are_refused():
    with pytest.raises(ValueError, match="friction"):
        RoadParams(friction=0.0)
    with pytest.raises(ValueError, match="bank_angle_rad"):
        RoadParams(bank_angle_rad=1.0)
