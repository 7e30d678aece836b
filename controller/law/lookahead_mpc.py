"""The tubesteer MPC: actuator- and road-aware tube MPC on the augmented error model.

Prediction model :mod:`lookahead_model` (the wheel's lag a state, the command the input), started
from the estimate predicted over the actuator's dead time with the commands already sent, and
driven along the horizon by the curvature of the road the car will reach at each stage.

Stage cost (deviations from the steady cornering state of each stage's curvature and the
disturbance):  (z - z_ss)' Q (z - z_ss) + R (u - u_ss)^2 + R_rate (u - u_prev)^2, terminal weight
P of the discrete Riccati equation of (Q, R). Constraints: |u| <= max angle and
|u_k - u_(k-1)| <= max rate x T (hard, u_(-1) the last command sent), |a_y| <= a_max - margin_k
(soft, one slack with an exact l1 and a quadratic penalty).

Tubes (``tube``): margin_k for the error e = z - z_nominal under the ancillary law u = K e:
* ``probabilistic``: margin_k = z_q sqrt(c_k' Sigma_k c_k), Sigma_(k+1) = A_K Sigma_k A_K' +
  Sigma_w (the residuals' covariance), Sigma_0 the filter's covariance: each a_y row holds with
  probability q under Gaussian errors (a probabilistic reachable set, as stochastic MPC does).
* ``rigorous``: margin_k = support of c over the reachable set A_K^0 W (+) ... (+) A_K^(k-1) W
  of the box W (and the angle bound by the support of K): the plan's a_y and angle hold for
  every disturbance in W once the ancillary law is applied.
* ``none``: no margin (the conventional MPC of the same model).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from controller.law.actuator_model import ActuatorModel
from controller.law.lookahead_model import STATE_DIM, LookaheadModel, lookahead_model
from controller.law.model import G_MPS2, SteadyState, VehicleParams
from controller.law.mpc_config import SpeedGrid, TubeKind
from controller.law.mpc_design import TubeMargin
from controller.law.mpc_result import ActiveConstraints, MpcResult, SlackUsed, SolveStatus
from controller.law.qp_backend import QpBackend, QpStatus, make_backend

TUBES = (TubeKind.PROBABILISTIC, TubeKind.RIGOROUS, TubeKind.NONE)
_STATUS = {QpStatus.SOLVED: SolveStatus.SOLVED, QpStatus.INFEASIBLE: SolveStatus.INFEASIBLE,
           QpStatus.NOT_CONVERGED: SolveStatus.MAX_ITERATIONS,
           QpStatus.TIME_LIMIT: SolveStatus.TIME_LIMIT, QpStatus.ERROR: SolveStatus.SOLVER_ERROR}


@dataclass(frozen=True)
class LookaheadWeights:
    """Q diagonal for z = [e_y, de_y, e_psi, de_psi, delta] in [1/m^2, s^2/m^2, 1/rad^2,
    s^2/rad^2, 1/rad^2], R on the command's deviation from the steady steering [1/rad^2],
    R_rate on its change per sample [1/rad^2], slack penalties per m/s^2 of a_y."""

    state_weights: tuple[float, float, float, float, float] = (1.0, 0.0, 1.0, 0.0, 0.0)
    input_weight: float = 3.0
    input_rate_weight: float = 100.0
    slack_linear_weight: float = 1.0e3
    slack_quadratic_weight: float = 1.0e2


@dataclass(frozen=True)
class LookaheadConfig:
    horizon: int = 15
    sample_time_s: float = 0.02
    weights: LookaheadWeights = field(default_factory=LookaheadWeights)
    tube: TubeKind = TubeKind.PROBABILISTIC
    quantile: float = 0.99
    # the residual box W (half widths) per sample of z [m, m/s, rad, rad/s, rad]: the default
    # car's, made by `python -m tools.make_w` (configs/w_default_car.toml, 99 % quantile)
    w_halfwidth: tuple[float, float, float, float, float] = (0.000961, 0.0198, 0.000195,
                                                             0.0169, 0.0)
    lateral_acceleration_max_mps2: float = 0.4 * G_MPS2
    steering_angle_max_rad: float = math.radians(25.0)
    steering_rate_max_radps: float = math.radians(15.0)
    solver: str = "daqp"
    time_limit_s: float = 0.01
    grid: SpeedGrid = field(default_factory=SpeedGrid)


def free_stages(actuator: ActuatorModel, sample_time_s: float) -> int:
    """How many stages' a_y the QP leaves unconstrained: those up to the one at which the first
    command has moved the wheel halfway through the lag, ceil(tau ln 2 / T) (3 for the default
    EPS). Their a_y is the state's more than the plan's, and a bound there only buys slack."""
    return max(1, math.ceil(actuator.time_constant_s * math.log(2.0) / sample_time_s - 1e-9))


def _normal_quantile(q: float) -> float:
    from statistics import NormalDist
    return NormalDist().inv_cdf(q)


@dataclass(frozen=True, eq=False)
class LookaheadDesign:
    speed_mps: float
    model: LookaheadModel
    K: np.ndarray
    P: np.ndarray
    H: np.ndarray
    A_rows: np.ndarray       # general rows (rate, a_y upper, a_y lower)
    F: np.ndarray            # f = F p
    Zp: np.ndarray           # predicted states: Z = Su U + Zp p
    Su: np.ndarray
    rate_rows_p: np.ndarray  # rate row bounds' dependence on p
    ay_p: np.ndarray         # a_y = Ay_u U + ay_p p
    ay_u: np.ndarray
    margin_ay: np.ndarray    # static margins per stage [m/s^2] (rigorous / noise part)
    margin_angle: np.ndarray
    ay_gain_rows: np.ndarray  # c_k' for Sigma_0 (probabilistic)
    backend: QpBackend
    free_lateral_acceleration_stages: int


def design(vehicle: VehicleParams, actuator: ActuatorModel, config: LookaheadConfig,
           speed_mps: float) -> LookaheadDesign:
    N, T, n = config.horizon, config.sample_time_s, STATE_DIM
    model = lookahead_model(vehicle, speed_mps, actuator.time_constant_s)
    dm = model.discrete(T)
    Ad, Bu, Br, Bd = dm.Ad, dm.Bu, dm.Br, dm.Bd
    w = config.weights
    Q = np.diag(w.state_weights)
    R = w.input_weight
    P = sla.solve_discrete_are(Ad, Bu[:, None], Q, np.array([[R]]))
    K = -np.linalg.solve(np.array([[R + Bu @ P @ Bu]]), (Bu @ P @ Ad)[None, :])[0]
    AK = Ad + np.outer(Bu, K)
    # parameters p = [z0 (5), r_0..r_N (N + 1), d, u_prev]
    npar = n + N + 3
    i_r, i_d, i_up = n, n + N + 1, n + N + 2
    Su = np.zeros((N * n, N))
    Zp = np.zeros((N * n, npar))
    powers = [np.eye(n)]
    for _ in range(N):
        powers.append(Ad @ powers[-1])
    for k in range(N):
        rows = slice(k * n, (k + 1) * n)
        Zp[rows, :n] = powers[k + 1]
        for j in range(k + 1):
            Su[rows, j] = powers[k - j] @ Bu
            Zp[rows, i_r + j] = powers[k - j] @ Br
            Zp[rows, i_d] += powers[k - j] @ Bd
    z_r, u_r = model.steady_state(1.0, 0.0)
    z_d, u_d = model.steady_state(0.0, 1.0)
    Zss = np.zeros((N * n, npar))
    Uss = np.zeros((N, npar))
    for k in range(N):
        Zss[k * n:(k + 1) * n, i_r + k + 1] = z_r
        Zss[k * n:(k + 1) * n, i_d] = z_d
        Uss[k, i_r + k] = u_r
        Uss[k, i_d] = u_d
    Qbar = sla.block_diag(*([Q] * (N - 1) + [P]))
    D = np.eye(N) - np.eye(N, k=-1)
    Dp = np.zeros((N, npar))
    Dp[0, i_up] = 1.0
    E = Zp - Zss
    Hu = Su.T @ Qbar @ Su + R * np.eye(N) + w.input_rate_weight * D.T @ D
    Fu = Su.T @ Qbar @ E - R * Uss - w.input_rate_weight * D.T @ Dp
    H = np.zeros((N + 1, N + 1))
    H[:N, :N] = 2.0 * Hu
    H[N, N] = 2.0 * w.slack_quadratic_weight
    H = (H + H.T) / 2.0
    F = np.zeros((N + 1, npar))
    F[:N] = 2.0 * Fu
    # a_y at stages 1..N
    Cbar = np.kron(np.eye(N), model.Ca[None, :])
    ay_u = Cbar @ Su
    ay_p = Cbar @ Zp
    for k in range(N):
        ay_p[k, i_r + k + 1] += model.ca_r
        ay_p[k, i_d] += 1.0
    A_rows = np.vstack([
        np.hstack([D, np.zeros((N, 1))]),
        np.hstack([ay_u, -np.ones((N, 1))]),
        np.hstack([ay_u, np.ones((N, 1))]),
    ])
    # tube margins
    wbox = np.asarray(config.w_halfwidth, dtype=float)
    gain_rows = np.zeros((N, n))   # c' A_K^k, k = 1..N
    margin_ay = np.zeros(N)
    margin_angle = np.zeros(N)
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
        gain_rows[k] = model.Ca @ AKp
        if config.tube is TubeKind.RIGOROUS:
            margin_ay[k], margin_angle[k] = support_ay, support_u
        elif config.tube is TubeKind.PROBABILISTIC:
            margin_ay[k] = var_w  # variance; the filter's share is added per cycle
    backend = make_backend(config.solver, H, A_rows, config.time_limit_s)
    return LookaheadDesign(speed_mps, model, K, P, H, A_rows, F, Zp, Su, Dp, ay_p, ay_u,
                           margin_ay, margin_angle, gain_rows, backend,
                           free_stages(actuator, T))


class LookaheadMpc:
    """One design per grid speed, built on first use or by :meth:`prepare`."""

    def __init__(self, vehicle: VehicleParams, actuator: ActuatorModel,
                 config: LookaheadConfig | None = None) -> None:
        self.vehicle, self.actuator = vehicle, actuator
        self.config = config or LookaheadConfig()
        if self.config.tube not in TUBES:
            raise ValueError(f"tube must be one of {TUBES}, got {self.config.tube!r}")
        self._designs: dict[float, LookaheadDesign] = {}
        self._zq = _normal_quantile(self.config.quantile)
        self._plan: np.ndarray | None = None

    def design_at(self, speed_mps: float) -> LookaheadDesign:
        v = self.config.grid.nearest(speed_mps)
        d = self._designs.get(v)
        if d is None:
            d = design(self.vehicle, self.actuator, self.config, v)
            self._designs[v] = d
        return d

    def prepare(self, speeds: list[float] | None = None) -> None:
        for v in speeds if speeds is not None else self.config.grid.speeds():
            self.design_at(float(v))

    def reset(self) -> None:
        self._plan = None

    def solve(self, z0: np.ndarray, yaw_rates_radps: np.ndarray, disturbance_mps2: float,
              last_command_rad: float, speed_mps: float,
              error_covariance: np.ndarray | None = None) -> MpcResult:
        t0 = time.perf_counter()
        cfg = self.config
        d = self.design_at(speed_mps)
        N = cfg.horizon
        p = np.concatenate([z0, yaw_rates_radps, [disturbance_mps2, last_command_rad]])
        if not np.all(np.isfinite(p)):
            return self._fallback(d, SolveStatus.NON_FINITE_INPUT, 0, 0.0, t0,
                                  "non-finite state, curvature, disturbance or last command",
                                  last_command_rad)
        f = d.F @ p
        dmax = cfg.steering_rate_max_radps * cfg.sample_time_s
        amax = cfg.lateral_acceleration_max_mps2
        if cfg.tube is TubeKind.PROBABILISTIC:
            var = d.margin_ay.copy()
            if error_covariance is not None:
                var += np.einsum("ij,jk,ik->i", d.ay_gain_rows, error_covariance, d.ay_gain_rows)
            margin = self._zq * np.sqrt(np.maximum(var, 0.0))
        else:
            margin = d.margin_ay
        # the road's own demand is never cut (the car would leave the road to keep it): the
        # bound limits what the feedback adds to it; the stages before the first command has
        # moved the wheel halfway are not the QP's to change
        a_lim = np.maximum(amax - margin, speed_mps * np.abs(yaw_rates_radps[1:]))
        a_lim[:d.free_lateral_acceleration_stages] = np.inf
        ay_c = d.ay_p @ p
        angle = np.maximum(cfg.steering_angle_max_rad - d.margin_angle, 0.0)
        rate_c = d.rate_rows_p @ p
        inf = np.full(N, np.inf)
        lower = np.concatenate([-angle, [0.0], rate_c - dmax, -inf, -a_lim - ay_c])
        upper = np.concatenate([angle, [np.inf], rate_c + dmax, a_lim - ay_c, inf])
        sol = d.backend.solve(f, lower, upper)
        ok = sol.status is QpStatus.SOLVED and bool(np.all(np.isfinite(sol.v)))
        z_ss, u_ss = d.model.steady_state(float(yaw_rates_radps[0]), disturbance_mps2)
        steady = SteadyState(heading_error_rad=float(z_ss[2]), steering_rad=u_ss)
        margin_now = TubeMargin(0.0, 0.0, float(margin[0]), float(d.margin_angle[0]))
        status = _STATUS[sol.status] if ok else (
            SolveStatus.NON_FINITE_SOLUTION if sol.status is QpStatus.SOLVED
            else _STATUS[sol.status])
        if ok:
            plan = sol.v[:N].copy()
            self._plan = plan
            slack = max(float(sol.v[N]), 0.0)
            ay = d.ay_u @ plan + ay_c
            tol = 1e-3 * amax
            active_ay = bool(np.any(np.abs(ay) >= a_lim - tol))
            at_angle = bool(np.any(np.abs(plan) >= angle - 1e-6))
            steps = np.diff(np.concatenate([[last_command_rad], plan]))
            at_rate = bool(np.any(np.abs(steps) >= dmax - 1e-7))
            activity = (ActiveConstraints(False, False, active_ay, at_angle, at_rate, at_rate,
                                          False),
                        SlackUsed(0.0, 0.0, slack if slack > 1e-9 else 0.0, 0.0, 0.0))
            return MpcResult(float(plan[0]), steady, status, False, sol.iterations,
                             sol.solve_time_s, time.perf_counter() - t0,
                             self._states(d, plan, p), plan, margin_now, d.speed_mps,
                             cfg.tube, True, "", functools.partial(_activity, activity))
        return self._fallback(d, status, sol.iterations, sol.solve_time_s, t0,
                              sol.status.value, last_command_rad, steady)

    def _fallback(self, d: LookaheadDesign, status: SolveStatus, iterations: int,
                  solve_time_s: float, t0: float, detail: str, hold_rad: float,
                  steady: SteadyState | None = None) -> MpcResult:
        """The last plan shifted by one sample (its last input held), or, with no plan, the
        last command held (0 if that is not finite either)."""
        N = self.config.horizon
        if self._plan is not None and self._plan.size > 1:
            plan = np.append(self._plan[1:], self._plan[-1])
        else:
            plan = np.full(N, hold_rad if math.isfinite(hold_rad) else 0.0)
        self._plan = plan
        steady = steady or SteadyState(math.nan, math.nan)
        return MpcResult(float(plan[0]), steady, status, True, iterations, solve_time_s,
                         time.perf_counter() - t0, np.full((N + 1, STATE_DIM), math.nan), plan,
                         TubeMargin(0.0, 0.0, 0.0, 0.0), d.speed_mps, self.config.tube, True,
                         detail)

    @staticmethod
    def _states(d: LookaheadDesign, plan: np.ndarray, p: np.ndarray) -> np.ndarray:
        """The nominal plan's states z_0..z_N (N + 1, 5)."""
        z = d.Su @ plan + d.Zp @ p
        return np.vstack([p[:STATE_DIM], z.reshape(-1, STATE_DIM)])


def _activity(activity: tuple[ActiveConstraints, SlackUsed]) -> tuple[ActiveConstraints,
                                                                      SlackUsed]:
    return activity
