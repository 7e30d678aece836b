"""The tube MPC of SAE 2019-01-0693 (eq. 23-25) and its conventional twin, on DAQP or OSQP.

Deviation variables dx = x - x_ss [m, m/s, rad, rad/s] and dd = delta - delta_ss [rad] of the
error model (EQUATIONS.md sections 1-4). Per speed grid point the offline design
(:func:`controller.law.mpc_design.design_speed_point`) computes the disturbance-rejection gain K,
the terminal weight P, the tube set, the tightened constraints and the terminal set;
:class:`TubeMpc` then holds one QP per grid point, set up once, and per cycle only updates the
bounds and solves (warm-started).

The pieces: the configuration (controller.law.mpc_config), the offline design
(controller.law.mpc_design), the QP as matrices (controller.law.qp_layout), the solver back ends
(controller.law.mpc_backends), the result of a cycle (controller.law.mpc_result) and, here, the
MPC that schedules them on the speed grid and falls back on the shifted plan.

Decisions, each one a parameter of :class:`controller.law.mpc_config.MpcConfig`:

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
  faster here (see ``MpcConfig.solver`` and ``python -m tools.qp_bench``).
"""

from __future__ import annotations

import contextlib
import functools
import math
import time
from collections.abc import Callable, Iterable
from typing import NamedTuple

import numpy as np

from controller.law.disturbance import Disturbance, DisturbanceBox
from controller.law.model import SteadyState, VehicleParams
from controller.law.mpc_backends import DaqpBackend, MpcBackend, OsqpBackend
from controller.law.mpc_config import MpcConfig
from controller.law.mpc_design import SpeedPointDesign, TubeMargin, design_speed_point
from controller.law.mpc_result import (
    ActiveConstraints,
    MpcResult,
    SlackUsed,
    SolveStatus,
    WorkedOutOnce,
)
from controller.law.qp_layout import QpLayout


class _Problem:
    """A grid point: its design, its QP layout and the backend solving it."""

    def __init__(self, design: SpeedPointDesign, config: MpcConfig) -> None:
        self.design = design
        self.layout = QpLayout(design, config)
        self.backend: MpcBackend
        if config.solver == "daqp":
            self.backend = DaqpBackend(self.layout, config)
        else:
            self.backend = OsqpBackend(self.layout, config.osqp)


class _Plan(NamedTuple):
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

    @property
    def designs(self) -> dict[float, SpeedPointDesign]:
        """The speed points built so far (grid speed [m/s] -> design), for a design file."""
        return {v: p.design for v, p in self._problems.items()}

    def add_designs(self, designs: dict[float, SpeedPointDesign]) -> None:
        """Take designs built before (a design file), each with its QP set up now; the node is
        then prepared for them (as after :meth:`prepare`)."""
        for v, d in designs.items():
            self._problems[float(v)] = _Problem(d, self.config)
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
        activity = WorkedOutOnce(functools.partial(_activity, lay, raw.primal, p,
                                                   self.config.active_tolerance))
        return MpcResult(delta_feedback_rad=delta, steady_state=ss, status=status, fallback=False,
                         iterations=raw.iterations, solve_time_s=raw.solve_time_s,
                         wall_time_s=wall, nominal_states=states, nominal_inputs=inputs,
                         tube_margin=d.margin, grid_speed_mps=grid_speed, tube=self.config.tube,
                         curvature_within_design=abs(kappa) <= d.terminal_curvature_1pm,
                         activity_of=activity)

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
