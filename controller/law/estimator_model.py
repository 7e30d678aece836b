"""The model of the error-state Kalman filter: F, B, Q over a step, the steady state with the
filter's constant disturbance d [m/s^2] (see
:class:`controller.law.estimator_params.EstimatorParams` for the noise model), the
accelerometer's measurement row and the unit rows of the measured state entries, and the numpy
guard its calls run under.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from controller.law.estimator_params import ERROR_STATE_DIM, EstimatorParams, all_finite
from controller.law.model import (
    ErrorModel,
    SteadyState,
    VehicleParams,
    discretise,
    error_model,
)


def disturbance_input() -> np.ndarray:
    """Direction in which d [m/s^2] enters dx/dt of the error state: the de_y row only."""
    return np.array([0.0, 1.0, 0.0, 0.0])


def disturbance_steady_state(model: ErrorModel, curvature_1pm: float,
                             disturbance_mps2: float) -> SteadyState:
    """Steady cornering with a constant disturbance: the target an offset-free controller tracks.

    Solves rows 2 and 4 of 0 = A x_ss + B1 delta_ss + B2 Vx kappa + Bd d, Bd =
    :func:`disturbance_input`, for (e_psi_ss, delta_ss) with e_y = de_y = de_psi = 0. With d = 0
    it is :func:`controller.law.model.steady_state`. Units: kappa [1/m], d [m/s^2].
    """
    if not all_finite(curvature_1pm, disturbance_mps2):
        raise ValueError(f"curvature_1pm and disturbance_mps2 must be finite, got "
                         f"{curvature_1pm!r}, {disturbance_mps2!r}")
    psi_des_dot = model.speed_mps * curvature_1pm
    bd = disturbance_input()
    M = np.array([[model.A[1, 2], model.B1[1]], [model.A[3, 2], model.B1[3]]])
    rhs = -np.array([model.B2[1] * psi_des_dot + bd[1] * disturbance_mps2,
                     model.B2[3] * psi_des_dot + bd[3] * disturbance_mps2])
    e_psi, delta = np.linalg.solve(M, rhs)
    return SteadyState(heading_error_rad=float(e_psi), steering_rad=float(delta))


def initial_covariance(params: EstimatorParams, e_y_std_m: float,
                       e_psi_std_rad: float) -> np.ndarray:
    """P of a filter started from a pose of these standard deviations [m, rad]: de_y and
    de_psi at their initial standard deviations, the disturbance states (if any) at theirs."""
    variances = [e_y_std_m * e_y_std_m, params.initial_lateral_speed_std_mps**2,
                 e_psi_std_rad * e_psi_std_rad, params.initial_heading_rate_std_radps**2]
    if params.disturbance_state:
        variances.append(params.disturbance_initial_std_mps2**2)
    if params.bank_state:
        variances.append(params.bank_initial_std_mps2**2)
    return np.diag(variances)


def process_noise_covariance(params: EstimatorParams, dt_s: float) -> np.ndarray:
    """Q over a step of ``dt_s`` [s] (see :class:`EstimatorParams` for the derivation)."""
    w = np.asarray(params.process_noise_bound)
    variances = list(w**2 / 3.0 * dt_s / params.process_noise_step_s)
    if params.disturbance_state:
        variances.append(params.disturbance_random_walk_mps2_per_sqrt_s**2 * dt_s)
    if params.bank_state:
        variances.append(params.bank_random_walk_mps2_per_sqrt_s**2 * dt_s)
    return np.diag(variances)


@dataclass(frozen=True)
class Transition:
    """x(t + dt) = F x(t) + B [delta, psi_des_dot] + w, cov(w) = Q, at one speed.

    x is the filter state (4 or 5 rows); delta [rad] and psi_des_dot = Vx kappa [rad/s] are held
    over the step.
    """

    speed_mps: float
    dt_s: float
    F: np.ndarray
    B: np.ndarray
    Q: np.ndarray


@dataclass(frozen=True)
class HeldInputs:
    """The inputs held (zero-order) over a prediction step."""

    speed_mps: float
    curvature_1pm: float
    steering_rad: float

    @property
    def vector(self) -> np.ndarray:
        """[delta rad, psi_des_dot rad/s] as a column, the B input of :class:`Transition`."""
        return np.array([[self.steering_rad], [self.speed_mps * self.curvature_1pm]])


def error_state_transition(vehicle: VehicleParams, params: EstimatorParams, speed_mps: float,
                           dt_s: float) -> Transition:
    """F, B, Q of the (optionally augmented) error model over ``dt_s`` [s] at ``speed_mps``.

    The augmented model is discretised as one system (each disturbance a state with zero
    derivative, entering along :func:`disturbance_input`), so with ZOH the disturbance columns of
    F are the exact integral of e^{A tau} Bd over the step.
    """
    model = error_model(vehicle, max(speed_mps, params.min_model_speed_mps))
    extra = params.disturbance_dim
    if extra:
        n = ERROR_STATE_DIM + extra
        A = np.zeros((n, n))
        A[:ERROR_STATE_DIM, :ERROR_STATE_DIM] = model.A
        for j in range(extra):
            A[:ERROR_STATE_DIM, ERROR_STATE_DIM + j] = disturbance_input()
        zeros = np.zeros(extra)
        model = ErrorModel(speed_mps=model.speed_mps, A=A, B1=np.append(model.B1, zeros),
                           B2=np.append(model.B2, zeros))
    discrete = discretise(model, dt_s, params.discretisation)
    return Transition(speed_mps=model.speed_mps, dt_s=dt_s, F=discrete.Ad,
                      B=np.hstack([discrete.Bd, discrete.Ed]),
                      Q=process_noise_covariance(params, dt_s))


def lateral_acceleration_row(vehicle: VehicleParams, params: EstimatorParams, n: int,
                             speed_mps: float, curvature_1pm: float, steering_rad: float
                             ) -> tuple[np.ndarray, np.ndarray]:
    """(H (1 x n), offset (1,)) of the accelerometer's lateral acceleration [m/s^2]:
    a_y = A[1] x + B1[1] delta + (B2[1] + Vx) Vx kappa, plus d when
    ``params.accelerometer_feels_disturbance`` (never the bank's b)."""
    model = error_model(vehicle, max(speed_mps, params.min_model_speed_mps))
    vx = model.speed_mps
    H = np.zeros((1, n))
    H[0, :ERROR_STATE_DIM] = model.A[1]
    if params.accelerometer_feels_disturbance:
        H[0, ERROR_STATE_DIM] = 1.0
    return H, np.array([model.B1[1] * steering_rad + (model.B2[1] + vx) * vx * curvature_1pm])


def unit_rows(n: int, indices: tuple[int, ...]) -> np.ndarray:
    """H (len(indices) x n, read-only) of measurements of the state entries ``indices``."""
    H = np.zeros((len(indices), n))
    H[np.arange(len(indices)), list(indices)] = 1.0
    H.setflags(write=False)
    return H


@dataclass
class RowSet:
    """What the updates of one set of measured state entries reuse (see
    :meth:`controller.law.estimator.ErrorStateEstimator._fuse_rows`), made once instead of per
    update."""

    H: np.ndarray
    """The unit rows (read-only, shared by every update)."""
    z: np.ndarray
    """The measurement column handed to filterpy, filled in place: filterpy reads it and keeps
    a deep copy of it (``KalmanFilter.z``), never the array itself."""
    variances: tuple[float, ...] = ()
    R: np.ndarray | None = None
    """diag(variances) of the latest update (read-only): a pose's std fields seldom change, and
    np.diag costs about a tenth of the update."""


_R = TypeVar("_R")


def quiet(method: Callable[..., _R]) -> Callable[..., _R]:
    """Run an estimator call with numpy's overflow warnings off.

    Absurd but finite inputs (1e300 rad of steering) can overflow; the result is checked for
    finiteness and undone, so the warning would only be noise in the node's log.
    """
    # a with-block per call, not np.errstate as a decorator (half the instructions): numpy
    # 1.26, which pyproject.toml admits, shares one errstate object between the calls of a
    # decorated method, wrong as soon as two threads drive estimators
    @functools.wraps(method)
    def guarded(*args: object, **kwargs: object) -> _R:
        with np.errstate(all="ignore"):
            return method(*args, **kwargs)
    return guarded
