"""The error-state bicycle model of SAE 2019-01-0693 (paper eqs. 1-12; Rajamani ch. 2-3).

State x = [e_y, de_y/dt, e_psi, de_psi/dt] in [m, m/s, rad, rad/s]: e_y is the lateral distance of
the centre of gravity from the reference path (left positive), e_psi = psi - psi_des. Inputs: the
front road-wheel angle delta [rad] and the desired yaw rate psi_des_dot = Vx * kappa [rad/s].

Decision (EQUATIONS.md section 1): Cf and Cr are per tyre; an axle has 2 Cf and 2 Cr.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import NamedTuple

import numpy as np
from scipy.linalg import expm

G_MPS2 = 9.81


@dataclass(frozen=True)
class VehicleParams:
    """Nominal car of the paper's Table 1.

    Cornering stiffnesses are per tyre (an axle has twice the value).
    """

    mass_kg: float = 1412.0
    yaw_inertia_kgm2: float = 1523.0
    cg_to_front_m: float = 1.016
    cg_to_rear_m: float = 1.562
    cornering_stiffness_front_npr: float = 60000.0
    cornering_stiffness_rear_npr: float = 110000.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0.0:
                raise ValueError(f"VehicleParams.{f.name} must be a finite positive number, "
                                 f"got {value!r}")

    @property
    def wheelbase_m(self) -> float:
        return self.cg_to_front_m + self.cg_to_rear_m

    @property
    def understeer_gradient_rad_per_mps2(self) -> float:
        """Kv of Rajamani eq. 3.15: delta_ss = L kappa + Kv Vx^2 kappa."""
        m, lf, lr = self.mass_kg, self.cg_to_front_m, self.cg_to_rear_m
        cf, cr = self.cornering_stiffness_front_npr, self.cornering_stiffness_rear_npr
        L = self.wheelbase_m
        return lr * m / (2 * cf * L) - lf * m / (2 * cr * L)


def with_understeer_gradient(vehicle: VehicleParams, gradient_rad_per_mps2: float
                             ) -> VehicleParams:
    """``vehicle`` with one axle's tyres softened so that its understeer gradient is
    ``gradient_rad_per_mps2`` [rad/(m/s^2)]: the rear axle's for a car that understeers less
    than ``vehicle``, the front axle's for one that understeers more; mass, inertia and
    geometry unchanged. Softening (never stiffening) keeps every stiffness positive for any
    finite gradient."""
    if not math.isfinite(gradient_rad_per_mps2):
        raise ValueError(f"gradient_rad_per_mps2 must be finite, got {gradient_rad_per_mps2!r}")
    m, lf, lr, L = vehicle.mass_kg, vehicle.cg_to_front_m, vehicle.cg_to_rear_m, \
        vehicle.wheelbase_m
    cf, cr = vehicle.cornering_stiffness_front_npr, vehicle.cornering_stiffness_rear_npr
    # K = m / (2 L) (lr / Cf - lf / Cr), per tyre (Rajamani eq. 3.15)
    shift = 2.0 * L * gradient_rad_per_mps2 / m
    if gradient_rad_per_mps2 < vehicle.understeer_gradient_rad_per_mps2:
        return replace(vehicle, cornering_stiffness_rear_npr=lf / (lr / cf - shift))
    if gradient_rad_per_mps2 > vehicle.understeer_gradient_rad_per_mps2:
        return replace(vehicle, cornering_stiffness_front_npr=lr / (lf / cr + shift))
    return vehicle


@dataclass(frozen=True)
class ErrorModel:
    """Continuous-time error dynamics dx/dt = A x + B1 delta + B2 psi_des_dot at one speed."""

    speed_mps: float
    A: np.ndarray
    B1: np.ndarray
    B2: np.ndarray


def error_model(params: VehicleParams, speed_mps: float) -> ErrorModel:
    """The matrices A, B1, B2 of EQUATIONS.md section 1 at longitudinal speed ``speed_mps``."""
    if not math.isfinite(speed_mps) or speed_mps <= 0.0:
        raise ValueError(f"speed_mps must be finite and positive, got {speed_mps!r}")
    m, iz = params.mass_kg, params.yaw_inertia_kgm2
    lf, lr = params.cg_to_front_m, params.cg_to_rear_m
    cf2, cr2 = 2.0 * params.cornering_stiffness_front_npr, 2.0 * params.cornering_stiffness_rear_npr
    vx = speed_mps
    A = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [0.0, -(cf2 + cr2) / (m * vx), (cf2 + cr2) / m, (-cf2 * lf + cr2 * lr) / (m * vx)],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, -(cf2 * lf - cr2 * lr) / (iz * vx), (cf2 * lf - cr2 * lr) / iz,
             -(cf2 * lf**2 + cr2 * lr**2) / (iz * vx)],
        ]
    )
    B1 = np.array([0.0, cf2 / m, 0.0, cf2 * lf / iz])
    B2 = np.array([0.0, -(cf2 * lf - cr2 * lr) / (m * vx) - vx, 0.0,
                   -(cf2 * lf**2 + cr2 * lr**2) / (iz * vx)])
    return ErrorModel(speed_mps=vx, A=A, B1=B1, B2=B2)


class SteadyState(NamedTuple):
    """Steady cornering on constant curvature: e_y = de_y = de_psi = 0."""

    heading_error_rad: float
    steering_rad: float

    @property
    def state(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.heading_error_rad, 0.0])


def steady_state(model: ErrorModel, curvature_1pm: float) -> SteadyState:
    """Solve rows 2 and 4 of 0 = A x_ss + B1 delta_ss + B2 Vx kappa for (e_psi_ss, delta_ss)."""
    psi_des_dot = model.speed_mps * curvature_1pm
    M = np.array([[model.A[1, 2], model.B1[1]], [model.A[3, 2], model.B1[3]]])
    rhs = -np.array([model.B2[1], model.B2[3]]) * psi_des_dot
    e_psi, delta = np.linalg.solve(M, rhs)
    return SteadyState(heading_error_rad=float(e_psi), steering_rad=float(delta))


def steady_state_closed_form(params: VehicleParams, speed_mps: float,
                             curvature_1pm: float) -> SteadyState:
    """Rajamani eqs. 3.12-3.16, the test oracle for :func:`steady_state`."""
    m, lf, lr, L = params.mass_kg, params.cg_to_front_m, params.cg_to_rear_m, params.wheelbase_m
    cr = params.cornering_stiffness_rear_npr
    vx, k = speed_mps, curvature_1pm
    e_psi = -lr * k + lf * m * vx**2 * k / (2 * cr * L)
    delta = L * k + params.understeer_gradient_rad_per_mps2 * vx**2 * k
    return SteadyState(heading_error_rad=e_psi, steering_rad=delta)


def steady_sideslip_rad(params: VehicleParams, speed_mps: float, yaw_rate_radps: float,
                        lateral_acceleration_mps2: float) -> float:
    """The sideslip angle beta [rad] (the velocity's angle left of the heading) of the linear
    single-track car in steady motion at ``yaw_rate_radps`` with the tyres' lateral force per
    mass ``lateral_acceleration_mps2`` (what an accelerometer reads, a bank's share included):
    the rear axle carries m a lf / L of the force, at the slip angle beta - lr r / Vx.
    beta = lr r / Vx - m lf a / (2 Cr L): in steady cornering on the path, -e_psi of
    :func:`steady_state_closed_form`."""
    m, lf, lr, L = params.mass_kg, params.cg_to_front_m, params.cg_to_rear_m, params.wheelbase_m
    cr = params.cornering_stiffness_rear_npr
    return (lr * yaw_rate_radps / speed_mps
            - m * lf * lateral_acceleration_mps2 / (2.0 * cr * L))


@dataclass(frozen=True)
class DiscreteModel:
    """x+ = Ad x + Bd u (+ Ed psi_des_dot) over one sample of ``sample_time_s``."""

    speed_mps: float
    sample_time_s: float
    Ad: np.ndarray
    Bd: np.ndarray
    Ed: np.ndarray


def discretise(model: ErrorModel, sample_time_s: float = 0.02,
               method: str = "zoh") -> DiscreteModel:
    """Zero-order hold (default) or the paper's Euler form A_T = I + A T."""
    if not math.isfinite(sample_time_s) or sample_time_s <= 0.0:
        raise ValueError(f"sample_time_s must be finite and positive, got {sample_time_s!r}")
    n = model.A.shape[0]
    B = np.column_stack([model.B1, model.B2])
    if method == "zoh":
        M = np.zeros((n + 2, n + 2))
        M[:n, :n] = model.A * sample_time_s
        M[:n, n:] = B * sample_time_s
        E = expm(M)
        Ad, Bboth = E[:n, :n], E[:n, n:]
    elif method == "euler":
        Ad, Bboth = np.eye(n) + model.A * sample_time_s, B * sample_time_s
    else:
        raise ValueError(f"discretisation method must be 'zoh' or 'euler', got {method!r}")
    return DiscreteModel(speed_mps=model.speed_mps, sample_time_s=sample_time_s, Ad=Ad,
                         Bd=Bboth[:, :1].copy(), Ed=Bboth[:, 1:].copy())


def lateral_acceleration_rows(model: ErrorModel) -> tuple[np.ndarray, float]:
    """(C, D) of a_y = C dx + D dd + Vx^2 kappa (EQUATIONS.md section 4): row 2 of A and B1."""
    return model.A[1].copy(), float(model.B1[1])
