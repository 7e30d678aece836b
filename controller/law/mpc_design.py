"""The offline design of the tube MPC at one grid speed (deviation variables, EQUATIONS.md 1-4).

:func:`design_speed_point` computes the disturbance-rejection gain K, the terminal weight P, the
tube set, the tightened constraints and the terminal set (see :mod:`controller.law.mpc` for the
decisions behind each).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from controller.law.disturbance import Disturbance, DisturbanceBox
from controller.law.model import (
    DiscreteModel,
    ErrorModel,
    VehicleParams,
    discretise,
    error_model,
    lateral_acceleration_rows,
    steady_state,
)
from controller.law.mpc_config import MpcConfig, TubeKind
from controller.law.tube import (
    EmptySetError,
    Polytope,
    Zonotope,
    maximal_positively_invariant_set,
    mrpi_outer_approximation,
    reachable_sets,
    tighten_two_sided,
)


@dataclass(frozen=True)
class TubeMargin:
    """How much of each constraint the tube takes (the support of its row over the tube set)."""

    lateral_error_m: float
    heading_error_rad: float
    lateral_acceleration_mps2: float
    steering_rad: float
    steering_step_rad: float = 0.0
    """Taken from the rate step between successive nominal inputs (rigorous tube only)."""


@dataclass(frozen=True, eq=False)
class SpeedPointDesign:
    """The offline part of the MPC at one grid speed (all matrices in deviation variables).

    K (1x4) [rad per state unit], P (4x4) terminal weight, A_K = Ad + Bd K, the tube set
    (a point for TubeKind.NONE), the tightened bounds (x_bar: e_y [m], e_psi [rad], a_y
    [m/s^2], u_bar: steering [rad], each symmetric before the curvature shift), the rate step
    and its tightened value between nominal inputs [rad per sample], the terminal set and its
    design curvature kappa_f [1/m]; C, D the lateral-acceleration rows [m/s^2 per unit].
    """

    speed_mps: float
    tube: TubeKind
    model: ErrorModel
    discrete: DiscreteModel
    Q: np.ndarray
    R: float
    S: np.ndarray
    K: np.ndarray
    P: np.ndarray
    A_K: np.ndarray
    C: np.ndarray
    D: float
    disturbance: DisturbanceBox
    tube_set: Zonotope
    rpi_alpha: float | None
    rpi_terms: int | None
    margin: TubeMargin
    lateral_error_bar_m: float
    heading_error_bar_rad: float
    lateral_acceleration_bar_mps2: float
    steering_bar_rad: float
    rate_step_rad: float
    rate_bar_rad: float
    terminal_set: Polytope
    terminal_determinedness: int
    terminal_curvature_1pm: float
    steady_heading_per_curvature_rad_m: float
    steady_steering_per_curvature_rad_m: float


def _lqr_with_cross_term(Ad: np.ndarray, Bd: np.ndarray, Q: np.ndarray, R: float,
                         S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, P) for cost x'Qx + 2 x'S u + R u^2: u = K x, P the stabilising DARE solution."""
    Rm = np.array([[R]])
    P = sla.solve_discrete_are(Ad, Bd, Q, Rm, s=S.reshape(-1, 1))
    K = -np.linalg.solve(Rm + Bd.T @ P @ Bd, Bd.T @ P @ Ad + S.reshape(1, -1))
    P = (P + P.T) / 2.0
    return K, P


def design_speed_point(params: VehicleParams, disturbance: Disturbance, config: MpcConfig,
                       speed_mps: float) -> SpeedPointDesign:
    """Everything offline at ``speed_mps``: K, P, tube set, tightened bounds, terminal set.

    Raises :class:`controller.law.tube.EmptySetError` when W is too large for a tightened set.
    """
    disturbance = disturbance.at_speed(params, speed_mps, config.sample_time_s,
                                       config.discretisation)
    model = error_model(params, speed_mps)
    disc = discretise(model, config.sample_time_s, config.discretisation)
    Ad, Bd = disc.Ad, disc.Bd
    C, D = lateral_acceleration_rows(model)
    w = config.weights
    rho = w.lateral_acceleration_weight
    Q = np.diag(w.state_weights) + rho * np.outer(C, C)
    R = w.input_weight + rho * D * D
    S = rho * C * D
    K, P = _lqr_with_cross_term(Ad, Bd, Q, R, S)
    A_K = Ad + Bd @ K
    W = Zonotope.box(disturbance.as_array())
    rpi_alpha = rpi_terms = None
    if config.tube is TubeKind.PAPER:
        tube_set = reachable_sets(A_K, W, config.horizon)[-1]
    elif config.tube is TubeKind.RIGOROUS:
        rpi = mrpi_outer_approximation(A_K, disturbance.as_array(), config.rpi_epsilon,
                                       config.rpi_max_terms)
        tube_set, rpi_alpha, rpi_terms = rpi.set, rpi.alpha, rpi.terms
    else:
        tube_set = Zonotope.point(np.zeros(4))
    b = config.bounds
    e1, e3 = np.eye(4)[0], np.eye(4)[2]
    rows = np.vstack([e1, e3, C + D * K[0], K[0]])
    limits = np.array([b.lateral_error_max_m, b.heading_error_max_rad,
                       b.lateral_acceleration_max_mps2, b.steering_angle_max_rad])
    names = ("lateral_error_max_m", "heading_error_max_rad", "lateral_acceleration_max_mps2",
             "steering_angle_max_rad")
    tube_label = f"{config.tube.value} tube at {speed_mps:g} m/s: "
    try:
        _, hi = tighten_two_sided(rows, -limits, limits, tube_set, names)
    except EmptySetError as exc:
        raise EmptySetError(tube_label + str(exc)) from None
    ss = steady_state(model, 1.0)
    g_delta = ss.steering_rad
    rate_step = b.steering_rate_max_radps * config.sample_time_s
    rate_row = K[0] @ (A_K - np.eye(4))
    rate_margin = 0.0
    if config.tube is TubeKind.RIGOROUS:
        # the applied input moves by (dd_1 - dd_0) + K ((A_K - I) e + w) when the plan shifts
        rate_margin = float(tube_set.support(rate_row) + W.support(K[0]))
        if not rate_margin < rate_step:
            raise EmptySetError(
                f"{tube_label}tightened constraint 'steering_rate_max_radps' is empty: the tube "
                f"needs {rate_margin:.6g} rad per step, the limit is {rate_step:.6g}; the "
                "disturbance set W is too large for this constraint")
    margin = TubeMargin(*(float(v) for v in tube_set.support(rows)), steering_step_rad=rate_margin)
    rate_bar = rate_step - rate_margin
    # X_f: u = K x, the tightened X and U with a share f set aside for the steady state; for the
    # rigorous tube also the terminal law's step |K (A_K - I) x| within the tightened rate
    f = config.terminal_curvature_fraction
    kappa_f = min(f * hi[2] / speed_mps**2, f * hi[3] / abs(g_delta))
    term_rows = np.vstack([e1, e3, C + D * K[0], K[0]])
    term_bounds = np.array([hi[0], hi[1], (1.0 - f) * hi[2], (1.0 - f) * hi[3]])
    if config.tube is TubeKind.RIGOROUS:
        term_rows = np.vstack([term_rows, rate_row])
        term_bounds = np.append(term_bounds, rate_bar)
    H = np.vstack([term_rows, -term_rows])
    hb = np.concatenate([term_bounds, term_bounds])
    try:
        terminal, index = maximal_positively_invariant_set(A_K, H, hb)
    except EmptySetError as exc:
        raise EmptySetError(tube_label + "terminal set: " + str(exc)) from None
    return SpeedPointDesign(
        speed_mps=float(speed_mps), tube=config.tube, model=model, discrete=disc, Q=Q, R=float(R),
        S=S, K=K, P=P, A_K=A_K, C=C, D=D, disturbance=disturbance, tube_set=tube_set,
        rpi_alpha=rpi_alpha, rpi_terms=rpi_terms, margin=margin,
        lateral_error_bar_m=float(hi[0]), heading_error_bar_rad=float(hi[1]),
        lateral_acceleration_bar_mps2=float(hi[2]), steering_bar_rad=float(hi[3]),
        rate_step_rad=rate_step, rate_bar_rad=rate_bar, terminal_set=terminal,
        terminal_determinedness=index,
        terminal_curvature_1pm=float(kappa_f),
        steady_heading_per_curvature_rad_m=ss.heading_error_rad,
        steady_steering_per_curvature_rad_m=g_delta)
