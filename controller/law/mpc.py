"""The tube MPC of SAE 2019-01-0693 (eq. 23-25) and its conventional twin, on DAQP or OSQP.

Deviation variables dx = x - x_ss [m, m/s, rad, rad/s] and dd = delta - delta_ss [rad] of the
error model (EQUATIONS.md sections 1-4). Per speed grid point the offline design
(:func:`design_speed_point`) computes the disturbance-rejection gain K, the terminal weight P, the
tube set, the tightened constraints and the terminal set; :class:`TubeMpc` then holds one QP per
grid point, set up once, and per cycle only updates the bounds and solves (warm-started).

Decisions, each one a parameter of :class:`MpcConfig`:

* Constraint set X (EQUATIONS.md section 4): |e_y| <= lateral_error_max_m, |e_psi - e_psi_ss| <=
  heading_error_max_rad (the heading error that steady cornering does not explain), and
  |a_y| <= lateral_acceleration_max_mps2 with a_y = C dx + D dd + Vx^2 kappa. U: |delta| <=
  steering_angle_max_rad, so dd in [-max - delta_ss, max - delta_ss].
* K is the LQR gain of the MPC's own stage cost, dx'Q dx + R dd^2 + rho a_dev^2 with
  a_dev = C dx + D dd the lateral acceleration of the deviation; P solves the same discrete
  Riccati equation. Hence V_f(A_K x) + l(x, Kx) = V_f(x) (the paper's condition (2)), and with no
  constraint active the tube controller's input equals the conventional one's. The a_y term
  matters: the a_y row is tightened by the support of (C + D K) over the tube, and for the Table 1
  W the plain LQR gain (rho = 0) makes that 10 to 14 m/s^2, more than the whole 0.4 g.
* Tube kinds: ``paper`` tightens by Z_N (eq. 20-21, as the paper; Z_N is not robustly invariant,
  so the tube argument does not hold for it); ``rigorous`` tightens by the outer approximation
  F(alpha, s) of the minimal RPI set (Rakovic et al. 2005) and is the one with the recursive-
  feasibility guarantee (Mayne, Seron, Rakovic 2005: with constant curvature within the terminal
  design curvature, the QP stays feasible without slack and the true state stays in X, the input
  in U); ``none`` is the paper's conventional MPC (no tightening, dx_0 = dx_meas, delta =
  delta_ss + dd_0).
* dx_0 in dx_meas (+) (-Z) is imposed exactly through the generators: dx_0 + G xi = dx_meas,
  |xi|_inf <= 1 (every tube set here is centred). A small cost on xi (generator_weight) breaks
  the tie between the many xi giving one dx_0.
* Soft: the state constraints (e_y, e_psi, a_y at stages 0..N-1), the terminal set and the rate
  of the applied command against the last one sent, each with its own slack (a fraction of the
  constraint's bound), with the exact l1 penalty plus a quadratic one. Hard: the input bounds
  (never empty: the interval only shifts with delta_ss) and the rate between successive nominal
  inputs (met by a constant input), so the QP is always feasible.
* The steering rate. Rigorous tube: when the plan shifts, the applied input moves by
  (dd_1 - dd_0) + K ((A_K - I) e + w), so the rate between successive nominal inputs is tightened
  by the support of K (A_K - I) F (+) K W, X_f also bounds the terminal law's step
  |K (A_K - I) x|, and the QP bounds |K dx_N - dd_{N-1}|: the shifted plan then meets the applied
  rate too, and the guarantee covers the rate. That needs a small W: for the Table 1 W, K w alone
  is several times the 0.3 deg step. Paper tube and conventional MPC: the rate is neither
  tightened nor in X_f (as in the paper; rate rows would shrink X_f to a sliver in e_psi that
  keeps its slack busy). Every path is rate-limited again by controller/law/limiter.py.
* The terminal set X_f is the maximal positively invariant set of A_K under the tightened
  constraints with u = K x. The a_y and input bounds move with curvature; X_f is computed with a
  fraction ``terminal_curvature_fraction`` of the tightened a_y and steering bounds set aside for
  the steady state, so it lies inside the tightened sets for every |kappa| <= kappa_f (reported
  as ``terminal_curvature_1pm``).
* Speed scheduling: the model, the steady state and every set come from the nearest grid speed;
  the road's steady lateral acceleration Vx^2 kappa in the a_y bound uses the measured speed.
* Solvers: DAQP (default; a dense dual active-set method on the condensed QP) or OSQP
  (``solver="osqp"``, ADMM on the sparse QP). Both solve the same QP; DAQP exactly and 20-50x
  faster here (see :class:`MpcConfig` and ``python -m tools.qp_bench``).
"""

from __future__ import annotations

import contextlib
import enum
import functools
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields
from typing import NamedTuple

import numpy as np
import osqp
import scipy.linalg as sla
import scipy.sparse as sp

from controller.law.disturbance import Disturbance, DisturbanceBox
from controller.law.model import (
    G_MPS2,
    DiscreteModel,
    ErrorModel,
    SteadyState,
    VehicleParams,
    discretise,
    error_model,
    lateral_acceleration_rows,
    steady_state,
)
from controller.law.tube import (
    EmptySetError,
    Polytope,
    Zonotope,
    maximal_positively_invariant_set,
    mrpi_outer_approximation,
    reachable_sets,
    tighten_two_sided,
)

#: The controller profiles: ``tubesteer`` (the actuator- and road-aware MPC of
#: controller.law.lookahead_mpc, the default of every command line) and ``paper`` (this module's
#: MPC, SAE 2019-01-0693 as published).
PROFILES = ("tubesteer", "paper")


class TubeKind(enum.Enum):
    """Which set the constraints are tightened by (see the module docstring)."""

    PAPER = "paper"
    RIGOROUS = "rigorous"
    NONE = "none"
    PROBABILISTIC = "probabilistic"
    """Chance-constraint tightening: the tubesteer profile's (controller.law.lookahead_mpc)."""


def _positive(owner: str, name: str, value: object, allow_zero: bool = False) -> None:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0.0 or (value == 0.0 and not allow_zero):
        kind = "non-negative" if allow_zero else "positive"
        raise ValueError(f"{owner}.{name} must be a finite {kind} number, got {value!r}")


def _check_all_positive(obj: object, allow_zero: tuple[str, ...] = ()) -> None:
    for f in fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, tuple):
            for i, v in enumerate(value):
                _positive(type(obj).__name__, f"{f.name}[{i}]", v, allow_zero=True)
        else:
            _positive(type(obj).__name__, f.name, value, allow_zero=f.name in allow_zero)


@dataclass(frozen=True)
class ConstraintBounds:
    """The constraint set X and U (EQUATIONS.md section 4) and the steering rate limit.

    lateral_error_max_m: half of a 3.75 m lane less half of a 1.75 m wide car. heading_error_
    max_rad: the small-angle limit of the error model (sin differs from the angle by 1 %).
    lateral_acceleration_max_mps2: 0.4 g, the validity of the linear tyre model the paper
    assumes. steering_angle_max_rad, steering_rate_max_radps: paper eq. 37, road-wheel angle.
    """

    lateral_error_max_m: float = 1.0
    heading_error_max_rad: float = 0.25
    lateral_acceleration_max_mps2: float = 0.4 * G_MPS2
    steering_angle_max_rad: float = math.radians(25.0)
    steering_rate_max_radps: float = math.radians(15.0)

    def __post_init__(self) -> None:
        _check_all_positive(self)


@dataclass(frozen=True)
class CostWeights:
    """Stage cost dx'Q dx + R dd^2 + rho (C dx + D dd)^2 and the slack penalty.

    state_weights: diagonal of Q in [1/m^2, s^2/m^2, 1/rad^2, s^2/rad^2]; input_weight: R in
    [1/rad^2]; lateral_acceleration_weight: rho in [s^4/m^2]. Slacks are fractions of their
    constraint's bound; slack_linear_weight is the exact (l1) penalty, which must exceed the
    constraints' multipliers for the softening to be exact, slack_quadratic_weight the quadratic
    one that keeps the QP strictly convex in the slacks. generator_weight [-] is a small cost
    on the squared tube generator coefficients xi: many xi give the same dx_0 (Z_N has 16
    generators in 4 dimensions), and without a tie-break the QP is degenerate and OSQP needs
    hundreds of iterations; the constraint dx_0 in dx (+) (-Z) is still imposed exactly.

    Defaults: Q = diag(10, 0, 1, 0), R = 1, rho = 0.1 give K with an e_y time constant of about
    0.45 s at 22 m/s, and leave half the a_y bound to the nominal plan with the Table 1 W (the
    Z_4 tube takes 1.95 of 3.92 m/s^2; rho = 0.03 would leave a quarter, rho = 0 nothing). The
    l1 weight 1e3 is about 250 times the largest multiplier of a soft row measured on random
    states (about 4 in these normalised units). The generator weight 1e-2 moved delta_feedback
    by at most 3e-4 rad against 0 in the same measurement.
    """

    state_weights: tuple[float, float, float, float] = (10.0, 0.0, 1.0, 0.0)
    input_weight: float = 1.0
    lateral_acceleration_weight: float = 0.1
    slack_linear_weight: float = 1.0e3
    slack_quadratic_weight: float = 1.0e2
    generator_weight: float = 1.0e-2

    def __post_init__(self) -> None:
        if len(self.state_weights) != 4:
            raise ValueError("CostWeights.state_weights must have 4 entries, got "
                             f"{len(self.state_weights)}")
        _check_all_positive(self, allow_zero=("lateral_acceleration_weight", "generator_weight"))


@dataclass(frozen=True)
class OsqpSettings:
    """OSQP settings used for every grid point (names as in OSQP 1.x).

    eps 1e-3 with polishing: the polished solution is exact once ADMM has found the active set,
    which it does in most cycles (the bench measures the error against a tight interior-point
    solution); max_iter 4000 is a few milliseconds here, well inside the 20 ms cycle.
    """

    eps_abs: float = 1e-3
    eps_rel: float = 1e-3
    max_iter: int = 4000
    check_termination: int = 5
    polishing: bool = True
    rho: float = 0.1
    adaptive_rho: bool = True

    def __post_init__(self) -> None:
        for name in ("eps_abs", "eps_rel", "rho"):
            _positive("OsqpSettings", name, getattr(self, name))
        for name in ("max_iter", "check_termination"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"OsqpSettings.{name} must be an integer >= 1, got {v!r}")

    def as_kwargs(self) -> dict[str, object]:
        return {"eps_abs": self.eps_abs, "eps_rel": self.eps_rel, "max_iter": self.max_iter,
                "check_termination": self.check_termination, "polishing": int(self.polishing),
                "rho": self.rho, "adaptive_rho": int(self.adaptive_rho), "warm_starting": 1,
                "verbose": 0}


@dataclass(frozen=True)
class SpeedGrid:
    """Grid speeds min_mps, min_mps + step_mps, ..., max_mps [m/s] (the last one included)."""

    min_mps: float = 3.0
    max_mps: float = 40.0
    step_mps: float = 0.5

    def __post_init__(self) -> None:
        _check_all_positive(self)
        if self.max_mps < self.min_mps:
            raise ValueError(f"SpeedGrid.max_mps {self.max_mps} is below min_mps {self.min_mps}")

    @functools.cached_property  # asked on every cycle (nearest), of frozen fields
    def size(self) -> int:
        return math.floor((self.max_mps - self.min_mps) / self.step_mps + 1e-9) + 1

    def speeds(self) -> np.ndarray:
        return self.min_mps + self.step_mps * np.arange(self.size)

    def nearest(self, speed_mps: float) -> float:
        """The grid speed nearest to ``speed_mps`` (the end points beyond the grid)."""
        i = min(max(round((speed_mps - self.min_mps) / self.step_mps), 0), self.size - 1)
        return self.min_mps + self.step_mps * i


@dataclass(frozen=True)
class MpcConfig:
    """Everything the MPC needs besides the car and W.

    horizon: N (paper Table 1: 4). sample_time_s: T [s]. discretisation: "zoh" or "euler".
    rpi_epsilon: relative accuracy of the mRPI outer approximation (F inside (1 + eps) F_inf);
    rpi_max_terms: most terms s tried. terminal_curvature_fraction: the share of the tightened
    a_y and steering bounds reserved for the steady state when computing X_f. iteration_budget:
    solver iterations above which a solved QP is still treated as a failure (<= osqp.max_iter).
    daqp_time_limit_s: DAQP's time limit per solve [s], the real-time bound of an active-set
    method, whose iteration count has no useful bound: a QP not solved within it falls back
    (status TIME_LIMIT). It never exceeds half of sample_time_s; 0 removes it (offline use
    only). 10 ms is half the 20 ms period, so the command still leaves before the next
    deadline (the rest of a cycle takes about 1 ms). Measured: tools.qp_bench gives p99
    0.1-0.4 ms for the paper and conventional QPs at N <= 8; the rigorous QP (260 generator
    coefficients) takes up to 17 ms from a cold start, and in the 80 km/h light-car run 1 of
    520 cycles reached the limit (max 8.6 ms otherwise).
    active_tolerance: a constraint counts as active within this fraction of its bound [-].
    solver: "daqp" (default; the dense dual active-set method of Arnstrom et al. on the condensed
    QP) or "osqp" (ADMM on the sparse QP). Why DAQP is the default: measured by tools.qp_bench
    on this QP, it is exact (the active set is solved, not approached) and 20 to 50 times faster
    (p50 26 us against 1.2 ms at N = 4), which the 20 ms loop's latency budget needs; OSQP needs
    hundreds of ADMM iterations here whatever its settings (rho, scaling, adaptive rho interval,
    a condensed form: each tried), and on the rigorous QP, with hundreds of generator
    coefficients, it often does not converge at all. OSQP stays a full backend of the same QP,
    tested against the same reference. rpi_epsilon 0.2 keeps the rigorous tube within 20 % of
    the minimal RPI set with about half the generators that 0.05 needs.
    """

    horizon: int = 4
    sample_time_s: float = 0.02
    discretisation: str = "zoh"
    tube: TubeKind = TubeKind.PAPER
    bounds: ConstraintBounds = field(default_factory=ConstraintBounds)
    weights: CostWeights = field(default_factory=CostWeights)
    osqp: OsqpSettings = field(default_factory=OsqpSettings)
    grid: SpeedGrid = field(default_factory=SpeedGrid)
    rpi_epsilon: float = 0.2
    rpi_max_terms: int = 2000
    terminal_curvature_fraction: float = 0.5
    iteration_budget: int = 4000
    daqp_time_limit_s: float = 0.01
    active_tolerance: float = 1e-3
    solver: str = "daqp"
    profile: str = "paper"

    def __post_init__(self) -> None:
        if not isinstance(self.horizon, int) or isinstance(self.horizon, bool) or self.horizon < 1:
            raise ValueError(f"MpcConfig.horizon must be an integer >= 1, got {self.horizon!r}")
        _positive("MpcConfig", "sample_time_s", self.sample_time_s)
        if self.discretisation not in ("zoh", "euler"):
            raise ValueError("MpcConfig.discretisation must be 'zoh' or 'euler', got "
                             f"{self.discretisation!r}")
        if not isinstance(self.tube, TubeKind):
            object.__setattr__(self, "tube", _tube_kind(self.tube))
        if self.tube is TubeKind.PROBABILISTIC:
            raise ValueError("MpcConfig.tube 'probabilistic' is the tubesteer profile's "
                             "([lookahead] tube); the paper MPC has paper, rigorous, none")
        if self.profile not in PROFILES:
            raise ValueError(f"MpcConfig.profile must be one of {', '.join(PROFILES)}, "
                             f"got {self.profile!r}")
        _positive("MpcConfig", "rpi_epsilon", self.rpi_epsilon)
        _positive("MpcConfig", "active_tolerance", self.active_tolerance)
        f = self.terminal_curvature_fraction
        if not isinstance(f, int | float) or not 0.0 <= f < 1.0:
            raise ValueError(f"MpcConfig.terminal_curvature_fraction must be in [0, 1), got {f!r}")
        t = self.daqp_time_limit_s
        if not isinstance(t, int | float) or isinstance(t, bool) or not 0.0 <= t < math.inf:
            raise ValueError(f"MpcConfig.daqp_time_limit_s must be >= 0 s (0: none), got {t!r}")
        for name in ("rpi_max_terms", "iteration_budget"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"MpcConfig.{name} must be an integer >= 1, got {v!r}")
        if self.iteration_budget > self.osqp.max_iter:
            raise ValueError(f"MpcConfig.iteration_budget {self.iteration_budget} exceeds "
                             f"osqp.max_iter {self.osqp.max_iter}")
        if self.solver not in ("osqp", "daqp"):
            raise ValueError(f"MpcConfig.solver must be 'osqp' or 'daqp', got {self.solver!r}")


def _tube_kind(value: object) -> TubeKind:
    try:
        return TubeKind(value)
    except ValueError:
        names = ", ".join(k.value for k in TubeKind)
        raise ValueError(f"MpcConfig.tube must be one of {names}, got {value!r}") from None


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


class SolveStatus(enum.Enum):
    """Outcome of one cycle. Anything but SOLVED means the fallback plan was used."""

    SOLVED = "solved"
    SOLVED_INACCURATE = "solved_inaccurate"
    MAX_ITERATIONS = "max_iterations"
    TIME_LIMIT = "time_limit"
    OVER_BUDGET = "over_iteration_budget"
    INFEASIBLE = "infeasible"
    NON_FINITE_INPUT = "non_finite_input"
    NON_FINITE_SOLUTION = "non_finite_solution"
    SOLVER_ERROR = "solver_error"


@dataclass(frozen=True)
class ActiveConstraints:
    """Which constraints bind (or are violated, using slack) in the returned plan.

    rate is the step between successive nominal inputs, applied_rate the step of the command
    against the last one sent; terminal is the terminal set X_f.
    """

    lateral_error: bool
    heading_error: bool
    lateral_acceleration: bool
    input_bound: bool
    rate: bool
    applied_rate: bool
    terminal: bool

    @property
    def any(self) -> bool:
        return any(getattr(self, f.name) for f in fields(self))


@dataclass(frozen=True)
class SlackUsed:
    """The largest violation of each soft constraint, in its own unit."""

    lateral_error_m: float
    heading_error_rad: float
    lateral_acceleration_mps2: float
    applied_rate_rad: float
    terminal: float
    """The terminal set's slack, a fraction of each half-space's offset [-]."""

    @property
    def any(self) -> bool:
        return any(getattr(self, f.name) > 0.0 for f in fields(self))


_NO_SLACK = SlackUsed(0.0, 0.0, 0.0, 0.0, 0.0)
_NOTHING_ACTIVE = ActiveConstraints(False, False, False, False, False, False, False)


def _no_activity() -> tuple[ActiveConstraints, SlackUsed]:
    """The activity of a fallback: no QP solution, so nothing binds and no slack is used."""
    return _NOTHING_ACTIVE, _NO_SLACK


@dataclass(frozen=True, slots=True, eq=False)
class MpcResult:
    """One cycle of the MPC. Angles [rad]; states as the error state, in deviation variables.

    delta_feedback_rad is eq. 25, raw: the node passes it through controller/law/limiter.py.
    fallback says that it comes from the shifted previous plan (status says why). nominal_states
    (N+1, 4) and nominal_inputs (N,) are the nominal plan (dx_i, dd_i). solve_time_s is the
    solver's own solve time, wall_time_s the update + solve wall time [s]; both 0 when no QP
    was solved. curvature_within_design: |kappa| <= kappa_f, where X_f is inside the tightened
    sets. detail: a reason for SOLVER_ERROR and NON_FINITE_INPUT.
    """

    delta_feedback_rad: float
    steady_state: SteadyState
    status: SolveStatus
    fallback: bool
    iterations: int
    solve_time_s: float
    wall_time_s: float
    nominal_states: np.ndarray
    nominal_inputs: np.ndarray
    tube_margin: TubeMargin
    grid_speed_mps: float
    tube: TubeKind
    curvature_within_design: bool
    detail: str = ""
    _activity_of: Callable[[], tuple[ActiveConstraints, SlackUsed]] = field(
        default=_no_activity, repr=False)
    #: the cache of _worked_out_activity (a slotted class has no instance dict for
    #: functools.cached_property)
    _activity: tuple[ActiveConstraints, SlackUsed] | None = field(
        default=None, init=False, repr=False)

    @property
    def _worked_out_activity(self) -> tuple[ActiveConstraints, SlackUsed]:
        # worked out on first use, after the command has gone out, not inside the cycle
        activity = self._activity
        if activity is None:
            activity = self._activity_of()
            object.__setattr__(self, "_activity", activity)
        return activity

    @property
    def active(self) -> ActiveConstraints:
        """Which constraints bind in the returned plan (nothing for a fallback)."""
        return self._worked_out_activity[0]

    @property
    def slack(self) -> SlackUsed:
        """The slack the returned plan uses (none for a fallback)."""
        return self._worked_out_activity[1]


#: entries of the per-cycle parameter vector of :meth:`QpLayout.parameters`
PARAMETERS = 9


class QpLayout:
    """The QP of eq. 23 at one grid point as matrices: min 1/2 z'Pz + q'z, l <= A z <= u.

    Variable vector z = [dx_0..dx_N, dd_0..dd_{N-1}, xi (tube generators), stage slacks (e_y,
    e_psi, a_y per stage), terminal slack, applied-rate slack]. P, q and A are fixed; l and u
    are affine in the cycle's parameters (the measurement, the curvature and the last command,
    :meth:`parameters`), and :meth:`bounds` gives them; ``l`` and ``u`` are the set-up values.
    Every inequality row except the dynamics and the initial condition is divided by its bound,
    so that the slacks (and the activity tolerance) are fractions of it. Any solver of
    l <= A z <= u can use it (DAQP condensed, OSQP as it is).
    """

    def __init__(self, design: SpeedPointDesign, config: MpcConfig) -> None:
        self.design = design
        N = config.horizon
        n = 4
        G = design.tube_set.generators if design.tube is not TubeKind.NONE else np.zeros((n, 0))
        m = G.shape[1]
        self.N, self.m = N, m
        self.ix_x = 0
        self.ix_u = n * (N + 1)
        self.ix_xi = self.ix_u + N
        self.ix_s = self.ix_xi + m
        self.ix_st = self.ix_s + 3 * N
        self.ix_sr = self.ix_st + 1
        nv = self.ix_sr + 1
        self.nv = nv
        b = config.bounds
        self.scale_ey = b.lateral_error_max_m
        self.scale_epsi = b.heading_error_max_rad
        self.scale_ay = b.lateral_acceleration_max_mps2
        self.scale_u = b.steering_angle_max_rad
        self.scale_rate = design.rate_step_rad
        Ad, Bd = design.discrete.Ad, design.discrete.Bd[:, 0]
        K = design.K[0]
        C, D = design.C, design.D
        entries: list[tuple[int, int, float]] = []
        lo: list[float] = []
        hi: list[float] = []

        def xcol(i: int) -> int:
            return self.ix_x + n * i

        def add(row: list[tuple[int, float]], low: float, high: float) -> int:
            r = len(lo)
            entries.extend((r, col, val) for col, val in row if val != 0.0)
            lo.append(low)
            hi.append(high)
            return r

        def group(first: int) -> np.ndarray:
            return np.arange(first, len(lo))

        # dynamics dx_{i+1} - Ad dx_i - Bd dd_i = 0
        for i in range(N):
            for k in range(n):
                row = [(xcol(i + 1) + k, 1.0), *((xcol(i) + j, -Ad[k, j]) for j in range(n))]
                add([*row, (self.ix_u + i, -Bd[k])], 0.0, 0.0)
        self.n_dynamics = len(lo)
        # initial: dx_0 + G xi = dx_meas (every tube set here is centred at the origin)
        first = len(lo)
        for k in range(n):
            add([(xcol(0) + k, 1.0), *((self.ix_xi + j, G[k, j]) for j in range(m))], 0.0, 0.0)
        self.rows_init = group(first)
        first = len(lo)
        for j in range(m):
            add([(self.ix_xi + j, 1.0)], -1.0, 1.0)
        self.rows_xi = group(first)
        # soft stage constraints, two rows each: row/scale + s >= low, row/scale - s <= high
        ebar = design.lateral_error_bar_m / self.scale_ey
        pbar = design.heading_error_bar_rad / self.scale_epsi
        self.rows_ey: list[int] = []
        self.rows_epsi: list[int] = []
        self.rows_ay_lo: list[int] = []
        self.rows_ay_hi: list[int] = []
        for i in range(N):
            s_ey, s_ep, s_ay = (self.ix_s + 3 * i + k for k in range(3))
            ey = [(xcol(i), 1.0 / self.scale_ey)]
            self.rows_ey += [add([*ey, (s_ey, 1.0)], -ebar, np.inf),
                             add([*ey, (s_ey, -1.0)], -np.inf, ebar)]
            ep = [(xcol(i) + 2, 1.0 / self.scale_epsi)]
            self.rows_epsi += [add([*ep, (s_ep, 1.0)], -pbar, np.inf),
                               add([*ep, (s_ep, -1.0)], -np.inf, pbar)]
            ay = [(xcol(i) + j, C[j] / self.scale_ay) for j in range(n)]
            ay.append((self.ix_u + i, D / self.scale_ay))
            self.rows_ay_lo.append(add([*ay, (s_ay, 1.0)], -np.inf, np.inf))
            self.rows_ay_hi.append(add([*ay, (s_ay, -1.0)], -np.inf, np.inf))
        # hard input bounds, shifted by delta_ss per cycle
        first = len(lo)
        for i in range(N):
            add([(self.ix_u + i, 1.0 / self.scale_u)], -np.inf, np.inf)
        self.rows_u = group(first)
        # hard rate between successive nominal inputs
        first = len(lo)
        rbar = design.rate_bar_rad / self.scale_rate
        for i in range(N - 1):
            step = 1.0 / self.scale_rate
            add([(self.ix_u + i + 1, step), (self.ix_u + i, -step)], -rbar, rbar)
        self.rows_rate = group(first)
        # soft terminal set (rows divided by their offsets) and |K dx_N - dd_{N-1}| <= rate step
        Hf, bf = design.terminal_set.H, design.terminal_set.b
        first = len(lo)
        for k in range(Hf.shape[0]):
            add([*((xcol(N) + j, Hf[k, j] / bf[k]) for j in range(n)), (self.ix_st, -1.0)],
                -np.inf, 1.0)
        if design.tube is TubeKind.RIGOROUS:
            # the shifted plan appends K dx_N after dd_{N-1}: keep that step within the rate too
            couple = [*((xcol(N) + j, K[j] / self.scale_rate) for j in range(n)),
                      (self.ix_u + N - 1, -1.0 / self.scale_rate)]
            add([*couple, (self.ix_st, 1.0)], -rbar, np.inf)
            add([*couple, (self.ix_st, -1.0)], -np.inf, rbar)
        self.rows_terminal = group(first)
        # soft applied rate: (dd_0 - K dx_0)/rate within (last - delta_ss - K dx_meas)/rate +- 1
        applied = [(xcol(0) + j, -K[j] / self.scale_rate) for j in range(n)]
        applied.append((self.ix_u, 1.0 / self.scale_rate))
        self.rows_applied = np.array([add([*applied, (self.ix_sr, 1.0)], -np.inf, np.inf),
                                      add([*applied, (self.ix_sr, -1.0)], -np.inf, np.inf)])
        first = len(lo)
        for j in range(self.ix_s, nv):
            add([(j, 1.0)], 0.0, np.inf)
        self.rows_slack = group(first)
        r, c, v = zip(*entries, strict=True)
        self.A = sp.csc_matrix((v, (r, c)), shape=(len(lo), nv))
        self.l = np.array(lo)
        self.u = np.array(hi)
        self.A_dense = self.A.toarray()
        groups = [self.rows_ey, self.rows_epsi, self.rows_ay_lo + self.rows_ay_hi, self.rows_u,
                  self.rows_rate if N > 1 else self.rows_u, self.rows_applied, self.rows_terminal]
        self.group_order = np.concatenate([np.asarray(g, dtype=int) for g in groups])
        self.group_starts = np.cumsum([0] + [len(g) for g in groups[:-1]])
        self.rows_ay_lo_arr = np.array(self.rows_ay_lo)
        self.rows_ay_hi_arr = np.array(self.rows_ay_hi)
        # cost sum dx'Q dx + 2 dx'S dd + R dd^2 + dx_N'P dx_N + l1 s + l2 s^2
        Pm = np.zeros((nv, nv))
        for i in range(N):
            a, ui = xcol(i), self.ix_u + i
            Pm[a:a + n, a:a + n] = 2.0 * design.Q
            Pm[a:a + n, ui] = Pm[ui, a:a + n] = 2.0 * design.S
            Pm[ui, ui] = 2.0 * design.R
        a = xcol(N)
        Pm[a:a + n, a:a + n] = 2.0 * design.P
        w = config.weights
        idx = np.arange(self.ix_xi, self.ix_s)
        Pm[idx, idx] = 2.0 * w.generator_weight
        idx = np.arange(self.ix_s, nv)
        Pm[idx, idx] = 2.0 * w.slack_quadratic_weight
        self.P_dense = Pm
        self.P = sp.triu(sp.csc_matrix(Pm), format="csc")
        self.q = np.zeros(nv)
        self.q[self.ix_s:] = w.slack_linear_weight
        self.K_floats = tuple(K.tolist())
        self._parametric_bounds(K)

    def parameters(self, dx_meas: np.ndarray, steering_ss_rad: float, road_lat_acc_mps2: float,
                   last_command_rad: float, feedforward_rad: float = 0.0,
                   feedback_weight: float = 1.0) -> np.ndarray:
        """The per-cycle parameter vector p of :meth:`bounds` (``PARAMETERS`` entries).

        dx_meas: measured deviation state; steering_ss_rad: delta_ss [rad];
        road_lat_acc_mps2: Vx^2 kappa [m/s^2]; the applied command is feedback_weight *
        delta_feedback + feedforward_rad [rad] and its step from last_command_rad [rad] is the
        rate-limited one: |delta_fb - (last - ff) / weight| <= rate step / weight.
        """
        x0, x1, x2, x3 = dx_meas
        return np.array([x0, x1, x2, x3, steering_ss_rad, road_lat_acc_mps2,
                         (last_command_rad - feedforward_rad) / feedback_weight,
                         1.0 / feedback_weight, 1.0])

    def bounds(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(l, u) at the parameters p of :meth:`parameters`: affine in p, fixed rows kept."""
        return self.l_fixed + self.l_of_p @ p, self.u_fixed + self.u_of_p @ p

    def _parametric_bounds(self, K: np.ndarray) -> None:
        """l = l_fixed + l_of_p p and u = u_fixed + u_of_p p: the rows that change per cycle.

        p = [dx_meas (4), delta_ss, Vx^2 kappa, target, 1/w, 1], target = (last - ff) / w:
        the initial condition dx_0 + G xi = dx_meas; the lateral acceleration bound shifted by
        the road's (-abar - Vx^2 kappa <= a_y <= abar - Vx^2 kappa); the input bound shifted by
        delta_ss; the applied rate (dd_0 - K dx_0) / r within (target - delta_ss - K dx_meas) /
        r -+ 1/w. Being affine, it composes with any fixed linear map of a backend (DAQP's
        condensing) into one matrix product per cycle.
        """
        d = self.design
        rows = self.l.size
        L = np.zeros((rows, PARAMETERS))
        U = np.zeros((rows, PARAMETERS))
        for k, r in enumerate(self.rows_init):
            L[r, k] = U[r, k] = 1.0
        abar = d.lateral_acceleration_bar_mps2 / self.scale_ay
        L[self.rows_ay_lo_arr, 5] = U[self.rows_ay_hi_arr, 5] = -1.0 / self.scale_ay
        L[self.rows_ay_lo_arr, 8], U[self.rows_ay_hi_arr, 8] = -abar, abar
        sbar = d.steering_bar_rad / self.scale_u
        L[self.rows_u, 4] = U[self.rows_u, 4] = -1.0 / self.scale_u
        L[self.rows_u, 8], U[self.rows_u, 8] = -sbar, sbar
        lo_row, hi_row = self.rows_applied
        ref = np.zeros(PARAMETERS)
        ref[:4] = -K / self.scale_rate
        ref[4], ref[6] = -1.0 / self.scale_rate, 1.0 / self.scale_rate
        L[lo_row], U[hi_row] = ref, ref
        L[lo_row, 7], U[hi_row, 7] = -1.0, 1.0
        fixed_l, fixed_u = self.l.copy(), self.u.copy()
        fixed_l[np.any(L != 0.0, axis=1)] = 0.0
        fixed_u[np.any(U != 0.0, axis=1)] = 0.0
        for a in (L, U, fixed_l, fixed_u):
            a.setflags(write=False)
        self.l_of_p, self.u_of_p, self.l_fixed, self.u_fixed = L, U, fixed_l, fixed_u

    def states(self, z: np.ndarray) -> np.ndarray:
        return z[self.ix_x:self.ix_u].reshape(self.N + 1, 4)

    def inputs(self, z: np.ndarray) -> np.ndarray:
        return z[self.ix_u:self.ix_u + self.N]


class RawSolution(NamedTuple):
    """What a backend returns: the nominal plan and the solver's own report.

    ``states`` (N+1, 4) and ``inputs`` (N,) are meaningful only when ``finite``; ``primal``
    gives the whole vector z of :class:`QpLayout` on demand (the activity report needs it,
    after the command has gone out; DAQP has to expand it from the condensed variables).
    """

    states: np.ndarray
    inputs: np.ndarray
    finite: bool
    status: SolveStatus
    iterations: int
    solve_time_s: float
    primal: Callable[[], np.ndarray]


class _OsqpBackend:
    """One OSQP workspace for one layout: set up once, then update(l, u) + solve()."""

    def __init__(self, layout: QpLayout, settings: OsqpSettings) -> None:
        self.layout = layout
        self.solver = osqp.OSQP()
        self.solver.setup(layout.P, layout.q, layout.A, layout.l, layout.u,
                          **settings.as_kwargs())

    def solve(self, p: np.ndarray) -> RawSolution:
        lay = self.layout
        lower, upper = lay.bounds(p)
        self.solver.update(l=lower, u=upper)
        res = self.solver.solve(raise_error=False)
        status = _OSQP_STATUS.get(res.info.status_val, SolveStatus.SOLVER_ERROR)
        z = np.full(lay.nv, math.nan) if res.x is None else np.asarray(res.x, dtype=float)
        return RawSolution(lay.states(z).copy(), lay.inputs(z).copy(),
                           bool(np.all(np.isfinite(z))), status, int(res.info.iter),
                           float(res.info.solve_time), functools.partial(np.copy, z))


_DAQP_INF = 1e30
_DAQP_STATUS = {1: SolveStatus.SOLVED, 2: SolveStatus.SOLVED, -1: SolveStatus.INFEASIBLE,
                -4: SolveStatus.MAX_ITERATIONS, -7: SolveStatus.TIME_LIMIT}


class _DaqpBackend:
    """The same QP on DAQP (dense dual active set), condensed once at set-up.

    The equality rows (dynamics and initial state) give z = M v + m(dx_meas), v the inputs,
    generator coefficients and slacks; the Hessian M'PM is dense and positive definite (R > 0,
    generator_weight > 0, slack_quadratic_weight > 0). Per cycle only the linear cost and the
    bounds change; rows that touch one variable of v become DAQP's simple bounds. The layout's
    bounds are affine in the cycle's parameters p, and so, through the condensing, are DAQP's
    bounds, its linear cost and the eliminated states: one matrix product per cycle
    (``self.T @ p + self.c``) gives them all.
    """

    def __init__(self, layout: QpLayout, config: MpcConfig) -> None:
        try:
            import daqp
        except ImportError as exc:  # a dependency, but an install can still lack it
            raise ValueError("MpcConfig.solver = 'daqp' needs the daqp package "
                             "(pip install daqp), or choose solver = 'osqp'") from exc
        if config.tube is not TubeKind.NONE and config.weights.generator_weight <= 0.0:
            raise ValueError("MpcConfig.solver = 'daqp' needs CostWeights.generator_weight > 0 "
                             "(a positive definite condensed Hessian)")
        A = layout.A.toarray()
        P = layout.P_dense
        nx = layout.ix_u
        nvar = layout.nv - nx
        eq = np.concatenate([np.arange(layout.n_dynamics), layout.rows_init])
        ineq = np.setdiff1d(np.arange(A.shape[0]), eq)
        Ex_inv = np.linalg.inv(A[eq][:, :nx])
        self.M = np.vstack([-Ex_inv @ A[eq][:, nx:], np.eye(nvar)])
        self.M_x = np.ascontiguousarray(self.M[:nx])
        self.nx, self.N = nx, layout.N
        H = self.M.T @ P @ self.M
        self.H = (H + H.T) / 2.0
        Ac = A[ineq] @ self.M
        single = [(i, int(np.flatnonzero(np.abs(Ac[i]) > 1e-14)[0])) for i in range(Ac.shape[0])
                  if np.count_nonzero(np.abs(Ac[i]) > 1e-14) == 1]
        bound_row: dict[int, int] = {}
        for i, j in single:
            bound_row.setdefault(j, i)
        bound_src = np.array([bound_row.get(j, -1) for j in range(nvar)])
        if np.any(bound_src < 0):
            raise ValueError("every condensed variable needs a bound row")
        div = np.array([Ac[r, j] for j, r in enumerate(bound_src)])
        general = np.setdiff1d(np.arange(Ac.shape[0]), bound_src)
        self.A_general = np.ascontiguousarray(Ac[general])
        # the eliminated states x_free = x_of_e l[eq] (l[eq] = u[eq]: 0 and dx_meas) are affine
        # in p, and so are the inequality rows once the states' share is moved to the bounds
        if np.any(layout.l_fixed[eq] != 0.0):
            raise ValueError("the equality rows must be parametric only")
        X = Ex_inv @ layout.l_of_p[eq]
        shift = A[ineq][:, :nx] @ X
        lo_T, lo_c = layout.l_of_p[ineq] - shift, layout.l_fixed[ineq]
        hi_T, hi_c = layout.u_of_p[ineq] - shift, layout.u_fixed[ineq]
        pos = (div > 0.0)[:, None]
        src = bound_src
        # a simple bound divides its row by the variable's coefficient (a negative one swaps)
        with np.errstate(invalid="ignore"):
            low_T = np.vstack([np.where(pos, lo_T[src], hi_T[src]) / div[:, None],
                               lo_T[general]])
            low_c = np.concatenate([np.where(pos[:, 0], lo_c[src], hi_c[src]) / div,
                                    lo_c[general]])
            up_T = np.vstack([np.where(pos, hi_T[src], lo_T[src]) / div[:, None],
                              hi_T[general]])
            up_c = np.concatenate([np.where(pos[:, 0], hi_c[src], lo_c[src]) / div,
                                   hi_c[general]])
        f_of_x = self.M.T @ P[:, :nx]
        self.n_rows = low_c.size
        self.n_var = nvar
        self.T = np.ascontiguousarray(np.vstack([low_T, up_T, f_of_x @ X, X]))
        self.c = np.concatenate([low_c, up_c, self.M.T @ layout.q, np.zeros(nx)])
        if not np.all(np.isfinite(self.T)) or np.any(np.isnan(self.c)):
            raise ValueError("DAQP condensing: the per-cycle map of the QP is not finite")
        self.model = daqp.Model()
        # the time limit is the real-time bound; the iteration cap only stops a cycling solver
        limit = config.daqp_time_limit_s
        if limit > 0.0:
            limit = min(limit, 0.5 * config.sample_time_s)
        self.settings = {"iter_limit": config.osqp.max_iter, "time_limit": limit}
        self._set_up = False
        self.layout = layout

    def qp_data(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(lower, upper, f, x_free) of the condensed QP at parameters p; infinite bounds are
        DAQP's +-1e30. A fresh array each call: DAQP keeps a view of what it was given."""
        out = self.T @ p
        out += self.c
        k = self.n_rows
        bounds = out[:2 * k]
        # (np.clip with scalar limits costs several times these two)
        np.minimum(bounds, _DAQP_INF, out=bounds)
        np.maximum(bounds, -_DAQP_INF, out=bounds)
        return out[:k], out[k:2 * k], out[2 * k:2 * k + self.n_var], out[2 * k + self.n_var:]

    def solve(self, p: np.ndarray) -> RawSolution:
        lower, upper, f, x_free = self.qp_data(p)
        if not self._set_up:
            sense = np.zeros(lower.size, dtype=np.int32)
            self.model.setup(self.H, f, self.A_general, upper, lower, sense)
            self.model.settings = {**self.model.settings, **self.settings}
            self._set_up = True
        else:
            self.model.update(f=f, bupper=upper, blower=lower)
        v, _, flag, info = self.model.solve()
        status = _DAQP_STATUS.get(int(flag), SolveStatus.SOLVER_ERROR)
        states = self.M_x @ v
        states += x_free
        # (np.add.reduce: the reduction v.sum() runs, without its Python-level wrapper)
        return RawSolution(states.reshape(self.N + 1, 4), v[:self.N],
                           math.isfinite(np.add.reduce(v)),
                           status, int(info["iterations"]), float(info["solve_time"]),
                           functools.partial(self._primal, v, x_free))

    def _primal(self, v: np.ndarray, x_free: np.ndarray) -> np.ndarray:
        z = self.M @ v
        z[:self.nx] += x_free
        return z


class _Problem:
    """A grid point: its design, its QP layout and the backend solving it."""

    def __init__(self, design: SpeedPointDesign, config: MpcConfig) -> None:
        self.design = design
        self.layout = QpLayout(design, config)
        if config.solver == "daqp":
            self.backend = _DaqpBackend(self.layout, config)
        else:
            self.backend = _OsqpBackend(self.layout, config.osqp)


@dataclass(frozen=True, slots=True, eq=False)
class _Plan:
    """A nominal plan kept for the fallback: states (N+1, 4), inputs (N,), gain, closed loop."""

    states: np.ndarray
    inputs: np.ndarray
    K: np.ndarray
    A_K: np.ndarray

    def shifted(self) -> _Plan:
        """Drop the first step; extend with the terminal law dd = K dx."""
        last = self.states[-1]
        states = np.vstack([self.states[1:], self.A_K @ last])
        inputs = np.append(self.inputs[1:], float(self.K[0] @ last))
        return _Plan(states, inputs, self.K, self.A_K)


class TubeMpc:
    """The MPC of one car, W and configuration, scheduled on the speed grid.

    Build it, call :meth:`prepare` at start-up (otherwise the first cycle at a new grid speed
    builds that point), then :meth:`solve` each cycle. Between cycles the object keeps, as its
    only state, the solver workspaces (for warm starts) and the last nominal plan (for the
    fallback); :meth:`reset` forgets the plan.
    """

    def __init__(self, params: VehicleParams, disturbance: Disturbance | None = None,
                 config: MpcConfig | None = None) -> None:
        self.params = params
        self.disturbance = disturbance if disturbance is not None else DisturbanceBox()
        self.config = config if config is not None else MpcConfig()
        self._problems: dict[float, _Problem] = {}
        self._refused: dict[float, Exception] = {}
        self._plan: _Plan | None = None
        self.build_times_s: dict[float, float] = {}
        self._prepared = False

    def prepare(self, speeds_mps: Iterable[float] | None = None) -> None:
        """Build the grid points around ``speeds_mps`` (every grid point by default).

        Each speed brings its nearest grid point and the two beside it, so that a speed
        wandering across a grid boundary stays on built points. After ``prepare`` no cycle ever
        builds: :meth:`solve` uses the nearest point already built (reported as
        ``grid_speed_mps``), so no set computation or solver setup happens in the loop.
        Raises :class:`controller.law.tube.EmptySetError` if W is too large at the nearest point.
        """
        grid = self.config.grid
        speeds = grid.speeds()
        if speeds_mps is None:
            targets = [float(v) for v in speeds]
        else:
            targets = [grid.nearest(v) for v in speeds_mps]
            step = float(speeds[1] - speeds[0]) if len(speeds) > 1 else 0.0
            around = {grid.nearest(v + d) for v in targets for d in (-step, step)}
            for v in sorted(around - set(targets)):
                # a neighbour that cannot be built (W too large there) is only skipped
                with contextlib.suppress(ValueError, RuntimeError):
                    self._problem(float(v))
        for v in targets:
            self._problem(float(v))
        self._prepared = True

    def covers(self, speed_mps: float) -> bool:
        """Whether a built point lies within one grid step of ``speed_mps`` (always true before
        :meth:`prepare`, when points are built on demand)."""
        if not self._prepared:
            return True
        step = self.config.grid.step_mps
        return any(abs(v - speed_mps) <= step for v in self._problems)

    def _scheduled(self, speed_mps: float) -> float:
        grid_speed = self.config.grid.nearest(speed_mps if math.isfinite(speed_mps) else 0.0)
        if not self._prepared or grid_speed in self._problems or not self._problems:
            return grid_speed
        return min(self._problems, key=lambda v: abs(v - grid_speed))

    def design(self, speed_mps: float) -> SpeedPointDesign:
        """The offline design at the grid speed nearest to ``speed_mps`` (built if needed)."""
        return self._problem(self.config.grid.nearest(speed_mps)).design

    def layout(self, speed_mps: float) -> QpLayout:
        """The QP matrices at the grid speed nearest to ``speed_mps`` (built if needed)."""
        return self._problem(self.config.grid.nearest(speed_mps)).layout

    @property
    def last_plan(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(states, inputs) of the plan the next fallback would shift, or None."""
        return None if self._plan is None else (self._plan.states, self._plan.inputs)

    def reset(self) -> None:
        """Forget the last nominal plan (a fallback then starts from the terminal law)."""
        self._plan = None

    def _problem(self, grid_speed: float) -> _Problem:
        problem = self._problems.get(grid_speed)
        if problem is None:
            if grid_speed in self._refused:
                # a point that cannot be built is not tried again every cycle
                raise self._refused[grid_speed]
            t0 = time.perf_counter()
            try:
                design = design_speed_point(self.params, self.disturbance, self.config,
                                            grid_speed)
                problem = _Problem(design, self.config)
            except (ValueError, RuntimeError) as exc:
                self._refused[grid_speed] = exc
                raise
            self._problems[grid_speed] = problem
            self.build_times_s[grid_speed] = time.perf_counter() - t0
        return problem

    def solve(self, error_state: np.ndarray, speed_mps: float, curvature_1pm: float,
              last_command_rad: float, feedforward_rad: float = 0.0,
              feedback_weight: float = 1.0) -> MpcResult:
        """One cycle: eq. 23 at the nearest grid speed and eq. 25, or the fallback.

        error_state: the measured x = [e_y, de_y/dt, e_psi, de_psi/dt] [m, m/s, rad, rad/s],
        not a deviation: the steady state of ``curvature_1pm`` [1/m] is subtracted here.
        speed_mps: measured Vx [m/s]. last_command_rad: the last command sent [rad].
        The command the node will send is feedback_weight * delta_feedback + feedforward_rad
        (eq. 36: lambda_1 and lambda_2 delta_circless); the QP keeps that command within one
        rate step of last_command_rad (soft, exact penalty). Never raises for bad numbers:
        non-finite input gives status NON_FINITE_INPUT and the fallback.
        """
        x = np.asarray(error_state, dtype=float).reshape(-1)
        values = x.tolist()
        finite = (len(values) == 4 and all(map(math.isfinite, values))
                  and math.isfinite(speed_mps)
                  and math.isfinite(curvature_1pm) and math.isfinite(last_command_rad)
                  and math.isfinite(feedforward_rad) and math.isfinite(feedback_weight)
                  and feedback_weight > 0.0)
        grid_speed = self._scheduled(speed_mps)
        try:
            problem = self._problem(grid_speed)
        except (ValueError, RuntimeError) as exc:
            return self._fallback(None, x, curvature_1pm, last_command_rad, grid_speed,
                                  SolveStatus.SOLVER_ERROR, 0, 0.0, 0.0, str(exc))
        if not finite:
            return self._fallback(problem, x, curvature_1pm, last_command_rad, grid_speed,
                                  SolveStatus.NON_FINITE_INPUT, 0, 0.0, 0.0,
                                  "non-finite or malformed input")
        d, lay = problem.design, problem.layout
        kappa = float(curvature_1pm)
        ss = SteadyState(d.steady_heading_per_curvature_rad_m * kappa,
                         d.steady_steering_per_curvature_rad_m * kappa)
        dx = values
        dx[2] -= ss.heading_error_rad
        p = lay.parameters(dx, ss.steering_rad, speed_mps * speed_mps * kappa, last_command_rad,
                           feedforward_rad, feedback_weight)
        if not all(map(math.isfinite, p.tolist())):
            # finite inputs whose products overflow (a weight of 1e-320): the affine bounds
            # would all be NaN (0 * inf), not just the rows the overflow is in
            return self._fallback(problem, x, curvature_1pm, last_command_rad, grid_speed,
                                  SolveStatus.NON_FINITE_INPUT, 0, 0.0, 0.0,
                                  "input too large: the QP's parameters overflow")
        t0 = time.perf_counter()
        raw = problem.backend.solve(p)
        wall = time.perf_counter() - t0
        status = raw.status
        if status is SolveStatus.SOLVED:
            if not raw.finite:
                status = SolveStatus.NON_FINITE_SOLUTION
            elif raw.iterations > self.config.iteration_budget:
                status = SolveStatus.OVER_BUDGET
        if status is not SolveStatus.SOLVED:
            return self._fallback(problem, x, kappa, last_command_rad, grid_speed, status,
                                  raw.iterations, raw.solve_time_s, wall, "")
        # the backend's own fresh arrays, nobody else writes them
        states, inputs = raw.states, raw.inputs
        states.setflags(write=False)
        inputs.setflags(write=False)
        # eq. 25 in floats: K (dx - dx_0*) + dd_0* about delta_ss
        # (written out: sum() over a generator's four terms, in its order, costs twice this)
        k0, k1, k2, k3 = lay.K_floats
        a0, a1, a2, a3 = dx
        b0, b1, b2, b3 = states[0].tolist()
        feedback = k0 * (a0 - b0) + k1 * (a1 - b1) + k2 * (a2 - b2) + k3 * (a3 - b3)
        delta = ss.steering_rad + feedback + inputs.item(0)
        self._plan = _Plan(states, inputs, d.K, d.A_K)
        # worked out later, from the solution and this cycle's parameters
        activity = functools.partial(_activity, lay, raw.primal, p,
                                     self.config.active_tolerance)
        return MpcResult(delta_feedback_rad=delta, steady_state=ss, status=status, fallback=False,
                         iterations=raw.iterations, solve_time_s=raw.solve_time_s,
                         wall_time_s=wall, nominal_states=states, nominal_inputs=inputs,
                         tube_margin=d.margin, grid_speed_mps=grid_speed, tube=self.config.tube,
                         curvature_within_design=abs(kappa) <= d.terminal_curvature_1pm,
                         _activity_of=activity)

    def _fallback(self, problem: _Problem | None, x: np.ndarray, curvature_1pm: float,
                  last_command_rad: float, grid_speed: float, status: SolveStatus,
                  iterations: int, solve_time: float, wall: float, detail: str) -> MpcResult:
        """The shifted previous nominal plan with the K feedback (eq. 25 on that plan).

        Without a previous plan the plan is the origin, i.e. the terminal law dd = K dx. With
        a non-finite measurement the feedback term is left out; with nothing usable at all the
        last command is returned (the limiter then holds the rate).
        """
        d = problem.design if problem is not None else None
        kappa = curvature_1pm if math.isfinite(curvature_1pm) else 0.0
        if d is not None:
            ss = SteadyState(d.steady_heading_per_curvature_rad_m * kappa,
                             d.steady_steering_per_curvature_rad_m * kappa)
        else:
            ss = SteadyState(0.0, 0.0)
        if self._plan is not None:
            plan = self._plan.shifted()
        elif d is not None:
            plan = _Plan(np.zeros((self.config.horizon + 1, 4)), np.zeros(self.config.horizon),
                         d.K, d.A_K)
        else:
            plan = None
        last = last_command_rad if math.isfinite(last_command_rad) else 0.0
        if plan is not None:
            self._plan = plan
            delta = ss.steering_rad + float(plan.inputs[0])
            if x.size == 4 and np.all(np.isfinite(x)):
                dx = x.copy()
                dx[2] -= ss.heading_error_rad
                delta += float(plan.K[0] @ (dx - plan.states[0]))
            states, inputs = plan.states, plan.inputs
        else:
            delta = last
            states = np.zeros((self.config.horizon + 1, 4))
            inputs = np.zeros(self.config.horizon)
        if not math.isfinite(delta):
            delta = last
        return MpcResult(delta_feedback_rad=float(delta), steady_state=ss, status=status,
                         fallback=True, iterations=iterations, solve_time_s=solve_time,
                         wall_time_s=wall, nominal_states=_readonly(states),
                         nominal_inputs=_readonly(inputs),
                         tube_margin=d.margin if d is not None else TubeMargin(0.0, 0.0, 0.0, 0.0),
                         grid_speed_mps=grid_speed, tube=self.config.tube,
                         curvature_within_design=d is not None
                         and abs(kappa) <= d.terminal_curvature_1pm,
                         detail=detail)


def _activity(lay: QpLayout, primal: Callable[[], np.ndarray], p: np.ndarray, tol: float
              ) -> tuple[ActiveConstraints, SlackUsed]:
    """Which row groups are within ``tol`` of a bound (rows are normalised), and the slacks."""
    z = primal()
    lower, upper = lay.bounds(p)
    Az = lay.A_dense @ z
    gap = np.minimum(Az - lower, upper - Az)
    near = np.minimum.reduceat(gap[lay.group_order], lay.group_starts) <= tol
    # slacks below the activity tolerance are solver noise, reported as zero
    s = z[lay.ix_s:lay.ix_st].reshape(lay.N, 3).max(axis=0)
    s = np.where(s > tol, s, 0.0)
    s_term = float(z[lay.ix_st]) if z[lay.ix_st] > tol else 0.0
    s_rate = float(z[lay.ix_sr]) if z[lay.ix_sr] > tol else 0.0
    active = ActiveConstraints(
        lateral_error=bool(near[0] or s[0] > 0.0), heading_error=bool(near[1] or s[1] > 0.0),
        lateral_acceleration=bool(near[2] or s[2] > 0.0), input_bound=bool(near[3]),
        rate=bool(near[4]) if lay.N > 1 else False, applied_rate=bool(near[5] or s_rate > 0.0),
        terminal=bool(near[6] or s_term > 0.0))
    slack = SlackUsed(lateral_error_m=float(s[0]) * lay.scale_ey,
                      heading_error_rad=float(s[1]) * lay.scale_epsi,
                      lateral_acceleration_mps2=float(s[2]) * lay.scale_ay,
                      applied_rate_rad=s_rate * lay.scale_rate, terminal=s_term)
    return active, slack


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


_OSQP_STATUS = {
    osqp.SolverStatus.OSQP_SOLVED: SolveStatus.SOLVED,
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE: SolveStatus.SOLVED_INACCURATE,
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED: SolveStatus.MAX_ITERATIONS,
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE: SolveStatus.INFEASIBLE,
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE: SolveStatus.INFEASIBLE,
    osqp.SolverStatus.OSQP_DUAL_INFEASIBLE: SolveStatus.INFEASIBLE,
    osqp.SolverStatus.OSQP_DUAL_INFEASIBLE_INACCURATE: SolveStatus.INFEASIBLE,
}
