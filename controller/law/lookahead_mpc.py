"""The tubesteer MPC: actuator- and road-aware tube MPC on the augmented error model.

Prediction model :mod:`lookahead_model` (the wheel's lag a state, the command the input), started
from the estimate predicted over the actuator's dead time with the commands already sent, and
driven along the horizon by the curvature of the road the car will reach at each stage.

The inputs: one per stage for the first ``single_input_stages`` stages, then each held for
``input_block_stages`` stages (move blocking: a horizon long enough to plan the steering the
rate limit spreads out, at low speed, for as many QP variables as a shorter one).

Stage cost (deviations from the steady cornering state of each stage's curvature and the
disturbance):  (z - z_ss)' Q (z - z_ss) + R (u - u_ss)^2 + R_rate (u - u_prev)^2, terminal weight
P of the discrete Riccati equation of (Q, R). Constraints: |u| <= max angle and
|u_k - u_(k-1)| <= max rate x T (hard, u_(-1) the last command sent: between blocks, where
the input changes), |a_y| <= a_max - margin_k
(soft, one slack with an exact l1 and a quadratic penalty).

Tubes (``tube``): margin_k for the error e = z - z_nominal under the ancillary law u = K e:
* ``probabilistic``: margin_k = z_q sqrt(c' Sigma_k c + a' P a), Sigma_0 = 0, Sigma_(k+1) =
  A_K Sigma_k A_K' + Sigma_w (the residuals' covariance), P the filter's covariance of
  (z_0, d_0) and a = [c, 1] the a_y row: each a_y row holds with probability q under Gaussian
  errors (a probabilistic reachable set, as stochastic MPC does). The car's state is the
  estimate's plus the filter's error, so the tube is the output-feedback one (Mayne et al.,
  Automatica 2006): the estimate moves off the plan under the ancillary law as the residuals
  drive it (Sigma_k), and the filter's error, which no law acts on, adds to the a_y at every
  stage as it is now (a' P a), not carried through A_K.
* ``rigorous``: margin_k = support of c over the reachable set A_K^0 W (+) ... (+) A_K^(k-1) W
  of the box W (and the angle bound by the support of K): the plan's a_y and angle hold for
  every disturbance in W once the ancillary law is applied.
* ``none``: no margin (the conventional MPC of the same model).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np
import scipy.linalg as sla

from controller.law.actuator_model import ActuatorModel
from controller.law.lookahead_config import LookaheadConfig
from controller.law.lookahead_model import STATE_DIM, LookaheadModel, lookahead_model
from controller.law.model import SteadyState, VehicleParams
from controller.law.mpc_config import TubeKind
from controller.law.mpc_design import TubeMargin
from controller.law.mpc_result import (
    ActiveConstraints,
    MpcResult,
    SlackUsed,
    SolveStatus,
    WorkedOutOnce,
)
from controller.law.qp_backend import (
    QP_INF,
    SOLVED,
    QpBackend,
    QpSolution,
    QpStart,
    make_backend,
)


def input_blocks(config: LookaheadConfig) -> np.ndarray:
    """M (N x n_v): the stages' inputs u = M v from the QP's input variables v (move
    blocking: each row a unit vector, each column a run of consecutive stages). Stages
    beyond ``single_input_stages`` (all of them if that is the horizon or more) are blocked."""
    N, block = config.horizon, config.input_block_stages
    single = min(config.single_input_stages, N)
    owner = [k if k < single else single + (k - single) // block for k in range(N)]
    M = np.zeros((N, owner[-1] + 1))
    M[np.arange(N), owner] = 1.0
    return M


def constrained_stages(blocks: np.ndarray, free: int) -> np.ndarray:
    """The stages 1..N whose a_y the QP bounds: after the ``free`` first, each stage whose
    input is a variable of its own, and the last stage of each block of ``blocks`` (M of
    :func:`input_blocks`)."""
    owner = blocks.argmax(axis=1)  # the variable of each stage 0..N-1
    N = owner.size
    last_of_block = np.append(owner[1:] != owner[:-1], True)
    single = blocks.sum(axis=0)[owner] == 1
    stages = np.arange(1, N + 1)
    return stages[(stages > free) & (single | last_of_block)]


def free_stages(actuator: ActuatorModel, sample_time_s: float) -> int:
    """How many stages' a_y the QP leaves unconstrained: those up to the one at which the first
    command has moved the wheel halfway through the lag, ceil(tau ln 2 / T) (3 for the default
    EPS). Their a_y is the state's more than the plan's, and a bound there only buys slack."""
    return max(1, math.ceil(actuator.time_constant_s * math.log(2.0) / sample_time_s - 1e-9))


@dataclass(frozen=True, eq=False)
class LookaheadDesign:
    """The offline part at one grid speed [m/s]: the condensed QP in the parameters
    p = [z_0 (5), r_0..r_N (N + 1), d_0..d_N (N + 1), m_0..m_N (N + 1), u_prev, 1] and the
    tube's margins.

    The QP's variables are the input variables v_0..v_(n_v - 1) (the stages' inputs u = M v,
    ``blocks`` M) and one a_y slack; its rows are the rate rows between successive variables
    (the first from u_prev), then each constrained stage's a_y with the slack taken off, then
    with it added. What moves with p is one product, ``parametric @ p``: the linear cost f
    (n_v + 1, the slack's exact penalty its constant) and the a_y of the constrained stages
    ``ay_stages`` at v = 0 (m); with the inputs, a_y = ay_u v + that. Everything else of the
    bounds is fixed (``lower_fixed``, ``upper_fixed``: the angle less the rigorous margin, the
    slack's, the rate step) but for the first rate row's, which is centred on u_prev, and the
    a_y rows', which are the cycle's a_y bound less that a_y. The states of stages 1..N are
    Z = Su v + Zp p (for a plan's record; the cycle does not need them). The constrained stages
    are those after ``free_stages``, every one among the single inputs' and the last of each
    block after. ``H`` and ``A_rows``, the QP's Hessian and constraint rows (the solver's
    workspace is :class:`LookaheadMpc`'s, set up from them). Steady cornering (z_ss, u_ss) per
    unit of r, of d and of m: ``steady_per_r``, ``steady_per_d``, ``steady_per_m``.

    The tube: per stage 1..N the a_y [m/s^2] and angle [rad] margins of the rigorous tube and
    the a_y variance W leaves (probabilistic); per constrained stage the square of the a_y
    margin W leaves, ``margin_sq_fixed``, to which a cycle adds the filter's share (z_q^2 a' P a
    with the probabilistic tube, the same at every stage).
    """

    speed_mps: float
    model: LookaheadModel
    K: np.ndarray
    parametric: np.ndarray
    Su: np.ndarray
    ay_u: np.ndarray
    lower_fixed: np.ndarray
    upper_fixed: np.ndarray
    steady_per_r: tuple[np.ndarray, float]
    steady_per_d: tuple[np.ndarray, float]
    steady_per_m: tuple[np.ndarray, float]
    margin_ay: np.ndarray
    margin_angle: np.ndarray
    variance_ay: np.ndarray
    margin_sq_fixed: np.ndarray
    free_stages: int
    H: np.ndarray
    A_rows: np.ndarray
    blocks: np.ndarray
    ay_stages: np.ndarray
    Zp: np.ndarray

    @functools.cached_property
    def stage_variable(self) -> np.ndarray:
        """The input variable of each stage 0..N-1 (the plan is v[stage_variable])."""
        return self.blocks.argmax(axis=1)

    @functools.cached_property
    def shift(self) -> tuple[np.ndarray, np.ndarray]:
        """:func:`shift_indices` of this QP: a solution carried one stage on."""
        return shift_indices(self.blocks, self.ay_stages.size)


def design(vehicle: VehicleParams, actuator: ActuatorModel, config: LookaheadConfig,
           speed_mps: float) -> LookaheadDesign:
    N, T, n = config.horizon, config.sample_time_s, STATE_DIM
    model = lookahead_model(vehicle, speed_mps, actuator.time_constant_s,
                            config.road_yaw_acceleration)
    dm = model.discrete(T)
    Ad, Bu, Br, Bd = dm.Ad, dm.Bu, dm.Br, dm.Bd
    w = config.weights
    Q = np.diag(w.state_weights)
    R = w.input_weight
    P = sla.solve_discrete_are(Ad, Bu[:, None], Q, np.array([[R]]))
    K = -np.linalg.solve(np.array([[R + Bu @ P @ Bu]]), (Bu @ P @ Ad)[None, :])[0]
    AK = Ad + np.outer(Bu, K)
    # parameters p = [z0 (5), r_0..r_N (N + 1), d_0..d_N (N + 1), m_0..m_N (N + 1), u_prev, 1]
    npar = n + 3 * N + 5
    i_r, i_d, i_m = n, n + N + 1, n + 2 * N + 2
    i_up, i_one = n + 3 * N + 3, n + 3 * N + 4
    powers = np.empty((N + 1, n, n))
    powers[0] = np.eye(n)
    for k in range(N):
        powers[k + 1] = Ad @ powers[k]
    # the state at stage k + 1 (rows k n .. k n + n - 1) takes the input of stage j <= k
    # through A^(k - j) B: one block lower-triangular Toeplitz matrix per input
    stage, source = np.tril_indices(N)

    def toeplitz(column: np.ndarray) -> np.ndarray:
        blocks = np.zeros((N, N, n))
        blocks[stage, source] = (powers[:N] @ column)[stage - source]
        return blocks.transpose(0, 2, 1).reshape(N * n, N)

    Su = toeplitz(Bu)
    Zp = np.zeros((N * n, npar))
    Zp[:, :n] = powers[1:].reshape(N * n, n)
    # stage k's step takes the road's yaw rate at its start (r_k) and, with the road's yaw
    # acceleration, at its end (r_(k+1))
    Zp[:, i_r:i_r + N] = toeplitz(Br)
    Zp[:, i_r + 1:i_r + N + 1] += toeplitz(dm.Br_end)
    Zp[:, i_d:i_d + N] = toeplitz(Bd)
    Zp[:, i_m:i_m + N] = toeplitz(dm.Bm)
    z_r, u_r = model.steady_state(1.0, 0.0)
    z_d, u_d = model.steady_state(0.0, 1.0)
    z_m, u_m = model.steady_state(0.0, 0.0, 1.0)
    Zss = np.zeros((N * n, npar))
    Uss = np.zeros((N, npar))
    stages = np.arange(N)
    Zss.reshape(N, n, npar)[stages, :, i_r + stages + 1] = z_r
    Zss.reshape(N, n, npar)[stages, :, i_d + stages + 1] = z_d
    Zss.reshape(N, n, npar)[stages, :, i_m + stages + 1] = z_m
    Uss[stages, i_r + stages] = u_r
    Uss[stages, i_d + stages] = u_d
    Uss[stages, i_m + stages] = u_m
    # Qbar = diag(Q, ..., Q, P), applied block by block
    weights = np.stack([Q] * (N - 1) + [P])

    def qbar_times(x: np.ndarray) -> np.ndarray:
        return (weights @ x.reshape(N, n, -1)).reshape(N * n, -1)

    # the QP's input variables v (u = M v); the rate rows between them: v_j - v_(j-1), v_(-1)
    # the last command
    M = input_blocks(config)
    nv = M.shape[1]
    D = np.eye(nv) - np.eye(nv, k=-1)
    Dp = np.zeros((nv, npar))
    Dp[0, i_up] = 1.0
    E = Zp - Zss
    Hu = (M.T @ (Su.T @ qbar_times(Su) + R * np.eye(N)) @ M
          + w.input_rate_weight * D.T @ D)
    Fu = M.T @ (Su.T @ qbar_times(E) - R * Uss) - w.input_rate_weight * D.T @ Dp
    Su = Su @ M
    H = np.zeros((nv + 1, nv + 1))
    H[:nv, :nv] = 2.0 * Hu
    H[nv, nv] = 2.0 * w.slack_quadratic_weight
    H = (H + H.T) / 2.0
    F = np.zeros((nv + 1, npar))
    F[:nv] = 2.0 * Fu
    F[nv, i_one] = w.slack_linear_weight  # the slack's exact (l1) penalty
    # a_y at the constrained stages: those the free ones leave (stages free + 1..N), each of
    # the single inputs' and the last of each block (a_y moves little within one)
    free = free_stages(actuator, T)
    ay_stages = constrained_stages(M, free)
    Cbar = np.kron(np.eye(N), model.Ca[None, :])
    ay_u = (Cbar @ Su)[ay_stages - 1]
    ay_p = Cbar @ Zp
    for k in range(N):
        ay_p[k, i_r + k + 1] += model.ca_r
        ay_p[k, i_d + k + 1] += 1.0
    ay_p = ay_p[ay_stages - 1]
    m = ay_stages.size
    A_rows = np.vstack([
        np.hstack([D, np.zeros((nv, 1))]),
        np.hstack([ay_u, -np.ones((m, 1))]),
        np.hstack([ay_u, np.ones((m, 1))]),
    ])
    # the tube's margins
    wbox = np.asarray(config.w_halfwidth, dtype=float)
    margin_ay = np.zeros(N)
    margin_angle = np.zeros(N)
    variance_ay = np.zeros(N)
    AKp = np.eye(n)
    support_ay = 0.0
    support_u = 0.0
    var_w = 0.0
    Sw = np.diag(wbox**2 / 3.0)
    for k in range(N):
        # reachable set of stage k + 1 adds A_K^k W
        support_ay += float(np.abs(model.Ca @ AKp) @ wbox)
        support_u += float(np.abs(K @ AKp) @ wbox)
        var_w += float(model.Ca @ AKp @ Sw @ AKp.T @ model.Ca)
        AKp = AK @ AKp
        if config.tube is TubeKind.RIGOROUS:
            margin_ay[k], margin_angle[k] = support_ay, support_u
        elif config.tube is TubeKind.PROBABILISTIC:
            variance_ay[k] = var_w  # the filter's share is added per cycle
    # an input variable's angle bound is the tightest of its stages'
    stage_angle = np.maximum(config.steering_angle_max_rad - margin_angle, 0.0)
    angle = np.array([stage_angle[M[:, j] > 0].min() for j in range(nv)])
    # the bounds in the order of the rows: the variables', the rate rows', each side's a_y
    # (the cycle fills in the first rate row's and the a_y rows' bound sides)
    step = config.steering_rate_max_radps * T
    lower = np.concatenate((-angle, [0.0], np.full(nv, -step), np.full(m, -QP_INF),
                            np.zeros(m)))
    upper = np.concatenate((angle, [QP_INF], np.full(nv, step), np.zeros(m),
                            np.full(m, QP_INF)))
    # the square of the a_y margin W leaves each constrained stage
    if config.tube is TubeKind.PROBABILISTIC:
        margin_sq = NormalDist().inv_cdf(config.quantile) ** 2 * variance_ay[ay_stages - 1]
    else:
        margin_sq = margin_ay[ay_stages - 1] ** 2
    return LookaheadDesign(speed_mps, model, K, np.vstack([F, ay_p]), Su, ay_u, lower, upper,
                           (z_r, u_r), (z_d, u_d), (z_m, u_m), margin_ay, margin_angle, variance_ay,
                           margin_sq, free, H, A_rows, M, ay_stages, Zp)


def estimate_ay_variance(model: LookaheadModel, covariance: np.ndarray) -> float:
    """The variance [m^2/s^4] of the estimate's lateral acceleration a' x, a = [Ca, 1], for a
    covariance of x = (z, d) (6 x 6): what the filter does not know of the a_y the QP bounds."""
    a = np.append(model.Ca, 1.0)
    return float(a @ covariance @ a)


class LookaheadMpc:
    """One design per grid speed, built on first use or by :meth:`prepare`."""

    def __init__(self, vehicle: VehicleParams, actuator: ActuatorModel,
                 config: LookaheadConfig | None = None) -> None:
        self.vehicle, self.actuator = vehicle, actuator
        self.config = config or LookaheadConfig()
        self._designs: dict[float, LookaheadDesign] = {}
        self._backends: dict[float, QpBackend] = {}
        # grid speeds whose design raised in build_neighbour: not tried there again
        self._unbuildable: set[float] = set()
        self._zq = NormalDist().inv_cdf(self.config.quantile)
        self._plan: np.ndarray | None = None
        # the last solution with duals, for an iterative solver's start one stage on
        self._solution: QpSolution | None = None

    def design_at(self, speed_mps: float) -> LookaheadDesign:
        v = self.config.grid.nearest(speed_mps)
        d = self._designs.get(v)
        if d is None:
            d = design(self.vehicle, self.actuator, self.config, v)
            self.add_designs({v: d})
        return d

    def build_neighbour(self, speed_mps: float) -> None:
        """Build the design of one grid speed at or next to ``speed_mps`` [m/s] not built yet
        (about 5 ms; none if all three are, or failed before), so that a speed change meets a
        design already built rather than building it within a cycle."""
        grid = self.config.grid
        here = grid.nearest(speed_mps)
        for v in (here, grid.nearest(here - grid.step_mps), grid.nearest(here + grid.step_mps)):
            if v not in self._designs and v not in self._unbuildable:
                try:
                    self.design_at(v)
                except Exception:
                    self._unbuildable.add(v)
                    raise
                return

    @property
    def designs(self) -> dict[float, LookaheadDesign]:
        """The speed points built so far (grid speed [m/s] -> design), for a design file."""
        return dict(self._designs)

    def add_designs(self, designs: dict[float, LookaheadDesign]) -> None:
        """Take designs built before (a design file), each with its solver set up now."""
        for v, d in designs.items():
            self._designs[float(v)] = d
            self._backends[float(v)] = make_backend(self.config.solver, d.H, d.A_rows,
                                                    self.config.time_limit_s)

    def _backend(self, d: LookaheadDesign) -> QpBackend:
        return self._backends[d.speed_mps]

    def prepare(self, speeds: list[float] | None = None) -> None:
        for v in speeds if speeds is not None else self.config.grid.speeds():
            self.design_at(float(v))

    @property
    def design_count(self) -> int:
        """How many speed points are built."""
        return len(self._designs)

    def reset(self) -> None:
        self._plan = None
        self._solution = None

    @property
    def plan(self) -> np.ndarray | None:
        """The last plan's command per stage [rad, the model's], None before the first."""
        return None if self._plan is None else self._plan.copy()

    def adopt_plan(self, plan: np.ndarray | None) -> None:
        """Take ``plan`` (another MPC's, in this one's units) as the last plan: what a
        solver failure holds; the next solve starts cold."""
        self._plan = None if plan is None else np.array(plan, dtype=float)
        self._solution = None

    def lateral_acceleration_margin(self, d: LookaheadDesign,
                                    error_covariance: np.ndarray | None = None) -> np.ndarray:
        """What the tube takes off |a_y| at stages 1..N [m/s^2]: the rigorous support, or the
        probabilistic quantile z_q sqrt(var_k) of W's share plus, if given, the filter's
        (``error_covariance`` of (z_0, d_0), 6 x 6: :func:`estimate_ay_variance`); zeros
        without a tube."""
        if self.config.tube is not TubeKind.PROBABILISTIC:
            return d.margin_ay
        var = d.variance_ay
        if error_covariance is not None:
            var = var + estimate_ay_variance(d.model, error_covariance)
        return self._zq * np.sqrt(np.maximum(var, 0.0))

    def solve(self, z0: np.ndarray, yaw_rates_radps: np.ndarray,
              disturbances_mps2: np.ndarray | float, last_command_rad: float, speed_mps: float,
              error_covariance: np.ndarray | None = None,
              steering_gain: float = 1.0, steering_offset_rad: float = 0.0,
              yaw_disturbances_radps2: np.ndarray | float = 0.0) -> MpcResult:
        """The plan from ``z0`` with the known inputs of stages 0..N: the yaw rates r_k
        [rad/s], the lateral-acceleration disturbances d_k [m/s^2] and the yaw-acceleration
        disturbances m_k [rad/s^2] (``yaw_disturbances_radps2``; one number: the same at every
        stage). The result's tube margin is the a_y margin [m/s^2] of the first
        constrained stage and the angle margin [rad] of stage 1. ``error_covariance``: the
        filter's covariance of (z0, d), 6 x 6 [m, m/s, rad, rad/s, rad, m/s^2], for the
        probabilistic tube's share of the estimate's error. ``steering_gain``: the car's
        wheel angle per model angle (the angle and rate bounds, the car's, are divided by
        it); ``steering_offset_rad``: the EPS's angle less the car's, the commands' (the angle
        bound, the EPS's, is moved by it)."""
        t0 = time.perf_counter()
        cfg = self.config
        d = self.design_at(speed_mps)
        N = cfg.horizon
        yaw_rates_radps = np.asarray(yaw_rates_radps, dtype=float)
        # p = [z0, r_0..r_N, d_0..d_N, m_0..m_N, u_prev, 1], filled in place (a scalar d or m
        # fills its block)
        p = np.empty(STATE_DIM + 3 * N + 5)
        p[:STATE_DIM] = z0
        p[STATE_DIM:STATE_DIM + N + 1] = yaw_rates_radps
        dist = p[STATE_DIM + N + 1:STATE_DIM + 2 * N + 2]
        dist[:] = disturbances_mps2
        yaw_dist = p[STATE_DIM + 2 * N + 2:STATE_DIM + 3 * N + 3]
        yaw_dist[:] = yaw_disturbances_radps2
        p[-2:] = last_command_rad, 1.0
        if not (np.isfinite(p).all() and (error_covariance is None
                                          or np.isfinite(error_covariance).all())):
            return self._fallback(d, SolveStatus.NON_FINITE_INPUT, 0, 0.0, t0,
                                  "non-finite state, curvature, disturbance, last command or "
                                  "covariance", last_command_rad)
        out = d.parametric @ p
        nv = d.blocks.shape[1]
        f, ay_c = out[:nv + 1], out[nv + 1:]
        margin_sq = d.margin_sq_fixed
        if error_covariance is not None and cfg.tube is TubeKind.PROBABILISTIC:
            margin_sq = margin_sq + self._zq**2 * estimate_ay_variance(d.model, error_covariance)
        margin = np.sqrt(np.maximum(margin_sq, 0.0))
        # the road's own demand is never cut (the car would leave the road to keep it): the
        # bound limits what the feedback adds to it
        a_lim = np.maximum(cfg.lateral_acceleration_max_mps2 - margin,
                           speed_mps * np.abs(yaw_rates_radps[d.ay_stages]))
        lower, upper = d.lower_fixed.copy(), d.upper_fixed.copy()
        rate0, m = nv + 1, ay_c.size
        if steering_gain != 1.0 or steering_offset_rad != 0.0:
            # the EPS's angle limit in model units, less the tube's angle margin (a model
            # angle already): each variable's bound is the design's, the limit moved and scaled
            limit = cfg.steering_angle_max_rad
            tube = limit - d.upper_fixed[:nv]
            upper[:nv] = np.maximum((limit - steering_offset_rad) / steering_gain - tube, 0.0)
            lower[:nv] = np.minimum(-(limit + steering_offset_rad) / steering_gain + tube, 0.0)
            lower[rate0:rate0 + nv] /= steering_gain
            upper[rate0:rate0 + nv] /= steering_gain
        lower[rate0] += last_command_rad
        upper[rate0] += last_command_rad
        upper[2 * nv + 1:2 * nv + 1 + m] = a_lim - ay_c
        lower[2 * nv + 1 + m:] = -(a_lim + ay_c)
        backend = self._backend(d)
        last, self._solution = self._solution, None
        start = None
        if backend.takes_start and last is not None:
            shift_v, shift_y = d.shift
            start = QpStart(last.v[shift_v], last.y[shift_y])
        sol = backend.solve(f, lower, upper, start)
        r0, d0, m0 = float(yaw_rates_radps[0]), float(dist[0]), float(yaw_dist[0])
        steady = SteadyState(
            heading_error_rad=float(r0 * d.steady_per_r[0][2] + d0 * d.steady_per_d[0][2]
                                    + m0 * d.steady_per_m[0][2]),
            steering_rad=r0 * d.steady_per_r[1] + d0 * d.steady_per_d[1]
            + m0 * d.steady_per_m[1])
        if sol.status in SOLVED and np.isfinite(sol.v).all():
            v = sol.v[:nv]
            plan = v[d.stage_variable]
            self._plan = plan
            if sol.y is not None:
                self._solution = sol
            slack = max(float(sol.v[nv]), 0.0)
            dmax = cfg.steering_rate_max_radps * cfg.sample_time_s / steering_gain
            activity = WorkedOutOnce(functools.partial(
                _activity, d.ay_u, v, ay_c, a_lim, 1e-3 * cfg.lateral_acceleration_max_mps2,
                lower[:nv], upper[:nv], plan, last_command_rad, dmax, slack))
            return MpcResult(float(plan[0]), steady, sol.status, False,
                             sol.iterations, sol.solve_time_s, time.perf_counter() - t0,
                             None, plan,
                             TubeMargin(0.0, 0.0, float(margin[0]), float(d.margin_angle[0])),
                             d.speed_mps, cfg.tube, True, "", activity)
        status = SolveStatus.NON_FINITE_SOLUTION if sol.status in SOLVED else sol.status
        return self._fallback(d, status, sol.iterations, sol.solve_time_s, t0,
                              sol.status.value, last_command_rad, steady)

    def _fallback(self, d: LookaheadDesign, status: SolveStatus, iterations: int,
                  solve_time_s: float, t0: float, detail: str, hold_rad: float,
                  steady: SteadyState | None = None) -> MpcResult:
        """The last plan shifted by one sample (its last input held), or, with no plan, the
        last command held (0 if that is not finite either)."""
        N = self.config.horizon
        self._solution = None  # the next solve is more than one stage on from it
        if self._plan is not None and self._plan.size > 1:
            plan = np.append(self._plan[1:], self._plan[-1])
        else:
            plan = np.full(N, hold_rad if math.isfinite(hold_rad) else 0.0)
        self._plan = plan
        steady = steady or SteadyState(math.nan, math.nan)
        return MpcResult(float(plan[0]), steady, status, True, iterations, solve_time_s,
                         time.perf_counter() - t0, None, plan,
                         TubeMargin(0.0, 0.0, 0.0, 0.0), d.speed_mps, self.config.tube, True,
                         detail)


def shift_indices(blocks: np.ndarray, ay_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices that carry a solution one stage on, as the MPC moves: of v (the input
    variables, then the slack) and of the rows' duals y (the input variables' bounds, the
    slack's, the rate rows, then each side's a_y rows, ``ay_rows`` of them). ``blocks``: M of
    :func:`input_blocks`. Each input variable, its bound and its rate row take those of the
    variable that holds the stage after its first (the last stage's for the last); the a_y rows
    each take the next stage's, the last repeated; the slack and its bound's dual stay."""
    N, nv = blocks.shape
    owner = blocks.argmax(axis=1)          # the variable of each stage
    first = blocks.argmax(axis=0)          # the first stage of each variable
    on_v = owner[np.minimum(first + 1, N - 1)]
    on_ay = np.minimum(np.arange(1, ay_rows + 1), ay_rows - 1)
    v = np.concatenate((on_v, [nv]))
    y = np.concatenate((on_v, [nv], nv + 1 + on_v, 2 * nv + 1 + on_ay,
                        2 * nv + 1 + ay_rows + on_ay))
    return v, y


def _activity(ay_u: np.ndarray, v: np.ndarray, ay_c: np.ndarray, a_lim: np.ndarray,
              a_tol: float, lower: np.ndarray, upper: np.ndarray, plan: np.ndarray,
              last_command_rad: float, step_rad: float,
              slack: float) -> tuple[ActiveConstraints, SlackUsed]:
    """Which constraints bind in a solved plan (input variables ``v`` within the angle bounds
    ``lower``, ``upper``; the stages' inputs ``plan``), worked out after the command has gone
    out."""
    ay = ay_u @ v + ay_c
    active_ay = bool(np.any(np.abs(ay) >= a_lim - a_tol))
    at_angle = bool(np.any(v >= upper - 1e-6) or np.any(v <= lower + 1e-6))
    steps = np.diff(np.concatenate([[last_command_rad], plan]))
    at_rate = bool(np.any(np.abs(steps) >= step_rad - 1e-7))
    return (ActiveConstraints(False, False, active_ay, at_angle, at_rate, at_rate, False),
            SlackUsed(0.0, 0.0, slack if slack > 1e-9 else 0.0, 0.0, 0.0))
