"""The error model of EQUATIONS.md sections 1-2 against its formulas and independent physics."""

import math

import numpy as np
import pytest
from scipy.linalg import expm

from controller.law.model import (
    VehicleParams,
    discretise,
    error_model,
    lateral_acceleration_rows,
    steady_state,
    steady_state_closed_form,
)

TABLE1 = VehicleParams()
OTHER = VehicleParams(mass_kg=1100.0, yaw_inertia_kgm2=1800.0, cg_to_front_m=1.2,
                      cg_to_rear_m=1.4, cornering_stiffness_front_npr=45000.0,
                      cornering_stiffness_rear_npr=52000.0)


@pytest.mark.parametrize("params", [TABLE1, OTHER])
@pytest.mark.parametrize("vx", [3.0, 16.7, 22.2, 40.0])
def test_matrices_match_the_written_out_formulas(params: VehicleParams, vx: float) -> None:
    m, iz = params.mass_kg, params.yaw_inertia_kgm2
    lf, lr = params.cg_to_front_m, params.cg_to_rear_m
    cf, cr = params.cornering_stiffness_front_npr, params.cornering_stiffness_rear_npr
    model = error_model(params, vx)
    a22 = -(2 * cf + 2 * cr) / (m * vx)
    a23 = (2 * cf + 2 * cr) / m
    a24 = (-2 * cf * lf + 2 * cr * lr) / (m * vx)
    a42 = -(2 * cf * lf - 2 * cr * lr) / (iz * vx)
    a43 = (2 * cf * lf - 2 * cr * lr) / iz
    a44 = -(2 * cf * lf**2 + 2 * cr * lr**2) / (iz * vx)
    expected_A = np.array([[0, 1, 0, 0], [0, a22, a23, a24], [0, 0, 0, 1], [0, a42, a43, a44]])
    np.testing.assert_allclose(model.A, expected_A, rtol=1e-14, atol=0)
    np.testing.assert_allclose(model.B1, [0, 2 * cf / m, 0, 2 * cf * lf / iz], rtol=1e-14)
    b22 = -(2 * cf * lf - 2 * cr * lr) / (m * vx) - vx
    b42 = -(2 * cf * lf**2 + 2 * cr * lr**2) / (iz * vx)
    np.testing.assert_allclose(model.B2, [0, b22, 0, b42], rtol=1e-14)


@pytest.mark.parametrize("vx", [5.0, 22.2])
def test_model_agrees_with_tyre_forces_of_the_bicycle(vx: float) -> None:
    """de_y and de_psi rows from slip angles and linear tyres (2 tyres per axle), independently."""
    p = TABLE1
    model = error_model(p, vx)
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = rng.normal(size=4) * [0.5, 0.5, 0.05, 0.1]
        delta, kappa = rng.normal() * 0.05, rng.normal() * 0.01
        psi_des_dot = vx * kappa
        vy = x[1] - vx * x[2]                      # de_y = vy + Vx e_psi
        r = x[3] + psi_des_dot                     # yaw rate
        alpha_f = delta - (vy + p.cg_to_front_m * r) / vx
        alpha_r = -(vy - p.cg_to_rear_m * r) / vx
        fyf = 2 * p.cornering_stiffness_front_npr * alpha_f
        fyr = 2 * p.cornering_stiffness_rear_npr * alpha_r
        vy_dot = (fyf + fyr) / p.mass_kg - vx * r
        r_dot = (p.cg_to_front_m * fyf - p.cg_to_rear_m * fyr) / p.yaw_inertia_kgm2
        xdot = model.A @ x + model.B1 * delta + model.B2 * psi_des_dot
        # e_y'' = vy' + Vx e_psi' and e_psi'' = r' (constant speed and curvature)
        assert xdot[1] == pytest.approx(vy_dot + vx * x[3], rel=1e-10, abs=1e-10)
        assert xdot[3] == pytest.approx(r_dot, rel=1e-10, abs=1e-10)
        # a_y = vy' + Vx r, the output constraint of EQUATIONS.md section 4
        C, D = lateral_acceleration_rows(model)
        ss = steady_state(model, kappa)
        a_y = C @ (x - ss.state) + D * (delta - ss.steering_rad) + vx**2 * kappa
        assert a_y == pytest.approx(vy_dot + vx * r, rel=1e-10, abs=1e-10)


@pytest.mark.parametrize("params", [TABLE1, OTHER])
@pytest.mark.parametrize("vx", [3.0, 10.0, 16.7, 22.2, 30.0, 40.0])
@pytest.mark.parametrize("kappa", [-0.05, -0.004, 0.0, 0.001, 0.01, 0.1])
def test_steady_state_matches_rajamani_closed_forms(params: VehicleParams, vx: float,
                                                    kappa: float) -> None:
    model = error_model(params, vx)
    ss = steady_state(model, kappa)
    oracle = steady_state_closed_form(params, vx, kappa)
    assert ss.heading_error_rad == pytest.approx(oracle.heading_error_rad, rel=1e-9, abs=1e-15)
    assert ss.steering_rad == pytest.approx(oracle.steering_rad, rel=1e-9, abs=1e-15)
    # and it is an equilibrium of the whole error model
    xdot = model.A @ ss.state + model.B1 * ss.steering_rad + model.B2 * vx * kappa
    np.testing.assert_allclose(xdot, 0.0, atol=1e-12)


def test_understeer_gradient_is_that_of_a_passenger_car() -> None:
    """EQUATIONS.md: per-tyre stiffness gives Kv of about 0.0046 rad/(m/s^2)."""
    assert TABLE1.understeer_gradient_rad_per_mps2 == pytest.approx(0.0046, abs=0.0002)


@pytest.mark.parametrize("vx", [5.0, 22.2])
def test_zero_order_hold_is_the_exact_sampled_system(vx: float) -> None:
    model = error_model(TABLE1, vx)
    T = 0.02
    d = discretise(model, T, "zoh")
    np.testing.assert_allclose(d.Ad, expm(model.A * T), rtol=1e-12, atol=1e-14)
    # Bd = int_0^T exp(A s) ds B, by composite Simpson on 64 panels
    s = np.linspace(0.0, T, 65)
    weights = np.ones(65)
    weights[1:-1:2], weights[2:-1:2] = 4.0, 2.0
    gamma = sum(w * expm(model.A * t) for w, t in zip(weights, s, strict=True)) * T / (3 * 64)
    np.testing.assert_allclose(d.Bd[:, 0], gamma @ model.B1, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(d.Ed[:, 0], gamma @ model.B2, rtol=1e-7, atol=1e-12)


def test_euler_is_the_papers_form() -> None:
    model = error_model(TABLE1, 22.2)
    d = discretise(model, 0.02, "euler")
    np.testing.assert_allclose(d.Ad, np.eye(4) + 0.02 * model.A)
    np.testing.assert_allclose(d.Bd[:, 0], 0.02 * model.B1)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_bad_speed_is_refused(bad: float) -> None:
    with pytest.raises(ValueError, match="speed_mps"):
        error_model(TABLE1, bad)


@pytest.mark.parametrize("field", ["mass_kg", "yaw_inertia_kgm2", "cg_to_front_m",
                                   "cornering_stiffness_rear_npr"])
def test_impossible_vehicle_is_refused_naming_the_field(field: str) -> None:
    with pytest.raises(ValueError, match=field):
        VehicleParams(**{field: -1.0})


def test_unknown_discretisation_is_refused() -> None:
    with pytest.raises(ValueError, match="zoh"):
        discretise(error_model(TABLE1, 10.0), 0.02, "tustin")
