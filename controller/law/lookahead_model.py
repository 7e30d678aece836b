"""The error-state bicycle model with the steering actuator's lag as a fifth state.

State z = [e_y, de_y/dt, e_psi, de_psi/dt, delta] in [m, m/s, rad, rad/s, rad]; the input u is the
commanded road-wheel angle [rad] after the dead time; known inputs per stage are the desired yaw
rate r = Vx kappa [rad/s] of the road ahead and a lateral-acceleration disturbance d [m/s^2]
(the estimator's integrating disturbance: tyre-force mismatch, gravity on a bank), which enters
the de_y row as in :func:`controller.law.estimator_model.disturbance_input`, and a
yaw-acceleration disturbance m [rad/s^2] (the yaw moment the tyres' shortfall takes, per unit
of yaw inertia: :func:`controller.law.tyre_saturation.axle_forecast`) on the de_psi row:

    dz/dt = Aa z + Bu u + Br r + Bd d + Bm m (+ Bdr dr/dt),   Aa = [[A, B1], [0, -1/tau]],
    Bu = [0, 0, 0, 0, 1/tau],  Bm = [0, 0, 0, 1, 0],  Bdr = [0, 0, 0, -1, 0]

The road's yaw acceleration dr/dt (``road_yaw_acceleration``; on by default) enters because
de_psi is the car's yaw rate less the road's: the car's yaw rate is continuous, so where the
road's yaw rate changes de_psi changes the other way. The constant-curvature model of the paper
(Rajamani eq. 2.45) drops the term, and with it the yaw moment it takes to turn the car into a
curve; u, r and d are then held over a step (zero-order). With the term, the road's yaw rate is
taken linear between its values at the step's two ends (a first-order hold: the curvature of a
road is continuous).

Lateral acceleration of the car (the accelerometer's reading on a flat road):
a_y = A[1] x + B1[1] delta + (B2[1] + Vx) r + d = Ca z + ca_r r + d.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from controller.law.model import VehicleParams, error_model

STATE_DIM = 5
STEER = 4  # the wheel angle's index in z
#: where the road's yaw acceleration [rad/s^2] enters dz/dt: -1 on de_psi
YAW_ACCELERATION_INPUT = np.array([0.0, 0.0, 0.0, -1.0, 0.0])
#: where a yaw-acceleration disturbance of the car [rad/s^2] enters dz/dt: +1 on de_psi (the
#: yaw moment the tyres' shortfall takes, per unit of yaw inertia)
YAW_DISTURBANCE_INPUT = np.array([0.0, 0.0, 0.0, 1.0, 0.0])


@dataclass(frozen=True)
class LookaheadModel:
    """Continuous-time augmented model at one speed [m/s]."""

    speed_mps: float
    time_constant_s: float
    A: np.ndarray    # 5 x 5
    Bu: np.ndarray   # 5
    Br: np.ndarray   # 5
    Bd: np.ndarray   # 5
    Ca: np.ndarray   # 5: a_y row
    ca_r: float      # a_y per r [m/s^2 per rad/s]
    road_yaw_acceleration: bool = False

    def discrete(self, dt_s: float) -> DiscreteLookahead:
        """Over ``dt_s`` [s]: u, d and m held (zero-order); r held too, or, with the road's yaw
        acceleration, linear between its values at the step's start and end (its slope the
        road's yaw acceleration)."""
        n = STATE_DIM
        if not self.road_yaw_acceleration:
            M = np.zeros((n + 4, n + 4))
            M[:n, :n] = self.A * dt_s
            M[:n, n] = self.Bu * dt_s
            M[:n, n + 1] = self.Br * dt_s
            M[:n, n + 2] = self.Bd * dt_s
            M[:n, n + 3] = YAW_DISTURBANCE_INPUT * dt_s
            E = expm(M)
            return DiscreteLookahead(dt_s, E[:n, :n].copy(), E[:n, n].copy(),
                                     E[:n, n + 1].copy(), np.zeros(n), E[:n, n + 2].copy(),
                                     E[:n, n + 3].copy())
        # the exponential of [[A, Bu, Br, Bdr, Bd], [0, 0, 0, 0, 0], [0, 0, 0, 1, 0], 0 ...]:
        # u and d constant, r with the constant slope dr/dt
        M = np.zeros((n + 5, n + 5))
        M[:n, :n] = self.A * dt_s
        M[:n, n] = self.Bu * dt_s
        M[:n, n + 1] = self.Br * dt_s
        M[:n, n + 2] = YAW_ACCELERATION_INPUT * dt_s
        M[:n, n + 3] = self.Bd * dt_s
        M[:n, n + 4] = YAW_DISTURBANCE_INPUT * dt_s
        M[n + 1, n + 2] = dt_s
        E = expm(M)
        # the slope is (r_end - r_start) / dt_s [rad/s^2]; E's column is the state per unit.
        # A step of no length (its limit) moves de_psi by the road's change alone.
        of_slope = E[:n, n + 2] / dt_s if dt_s > 0.0 else YAW_ACCELERATION_INPUT.copy()
        return DiscreteLookahead(dt_s, E[:n, :n].copy(), E[:n, n].copy(),
                                 E[:n, n + 1] - of_slope, of_slope, E[:n, n + 3].copy(),
                                 E[:n, n + 4].copy())

    def steady_state(self, r_radps: float, d_mps2: float,
                     yaw_disturbance_radps2: float = 0.0) -> tuple[np.ndarray, float]:
        """(z_ss, u_ss) of steady cornering at yaw rate r with disturbance d (and a yaw
        disturbance m): e_y, de_y and de_psi zero, the wheel at the command."""
        A = self.A
        m = YAW_DISTURBANCE_INPUT
        # unknowns e_psi, delta from rows 1 and 3 (with u = delta the lag row holds)
        M = np.array([[A[1, 2], A[1, 4]], [A[3, 2], A[3, 4]]])
        rhs = -np.array([self.Br[1] * r_radps + self.Bd[1] * d_mps2
                         + m[1] * yaw_disturbance_radps2,
                         self.Br[3] * r_radps + self.Bd[3] * d_mps2
                         + m[3] * yaw_disturbance_radps2])
        e_psi, delta = np.linalg.solve(M, rhs)
        z = np.zeros(STATE_DIM)
        z[2], z[STEER] = e_psi, delta
        return z, float(delta)


@dataclass(frozen=True)
class DiscreteLookahead:
    """z+ = Ad z + Bu u + Br r + Br_end r_end + Bd d + Bm m over ``dt_s`` [s]: r and r_end the
    road's yaw rate [rad/s] at the step's start and end."""

    dt_s: float
    Ad: np.ndarray
    Bu: np.ndarray
    Br: np.ndarray
    Br_end: np.ndarray
    Bd: np.ndarray
    Bm: np.ndarray

    def step(self, z: np.ndarray, u: float, r: float, r_end: float, d: float,
             m: float = 0.0) -> np.ndarray:
        """The state a step on from ``z``."""
        return (self.Ad @ z + self.Bu * u + self.Br * r + self.Br_end * r_end + self.Bd * d
                + self.Bm * m)


def lookahead_model(vehicle: VehicleParams, speed_mps: float, time_constant_s: float,
                    road_yaw_acceleration: bool = False) -> LookaheadModel:
    """The augmented model of the module docstring at ``speed_mps`` (> 0), with the road's
    yaw acceleration or without."""
    if not math.isfinite(time_constant_s) or time_constant_s <= 0.0:
        raise ValueError(f"time_constant_s must be positive, got {time_constant_s!r}")
    em = error_model(vehicle, speed_mps)
    A = np.zeros((STATE_DIM, STATE_DIM))
    A[:4, :4] = em.A
    A[:4, STEER] = em.B1
    A[STEER, STEER] = -1.0 / time_constant_s
    Bu = np.zeros(STATE_DIM)
    Bu[STEER] = 1.0 / time_constant_s
    Br = np.append(em.B2, 0.0)
    Bd = np.array([0.0, 1.0, 0.0, 0.0, 0.0])
    Ca = np.append(em.A[1], em.B1[1])
    return LookaheadModel(speed_mps, time_constant_s, A, Bu, Br, Bd, Ca,
                          float(em.B2[1] + speed_mps), bool(road_yaw_acceleration))
