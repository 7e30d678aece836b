"""The QP of eq. 23 on OSQP (and DAQP) against an independent solver, and the MPC's behaviour."""

import inspect
import math
from dataclasses import replace

import numpy as np
import pytest

from controller.law.disturbance import ContinuousDisturbance, DisturbanceBox
from controller.law.model import VehicleParams, steady_state
from controller.law.mpc import TubeMpc
from controller.law.mpc_config import MpcConfig, OsqpSettings, TubeKind
from controller.law.mpc_design import design_speed_point
from controller.law.mpc_result import MpcResult, SolveStatus
from tools.qp_bench import CLARABEL_TIGHT, CvxpyMpc

pytest.importorskip("cvxpy")

PARAMS = VehicleParams()
SPEED = 22.0
TIGHT = OsqpSettings(eps_abs=1e-5, eps_rel=1e-5, max_iter=20000, polishing=True)
CASES = {
    "paper": (TubeKind.PAPER, DisturbanceBox()),
    "none": (TubeKind.NONE, DisturbanceBox()),
    "rigorous": (TubeKind.RIGOROUS, ContinuousDisturbance()),
}


def _mpc(kind: TubeKind, W, **changes) -> TubeMpc:
    config = replace(MpcConfig(tube=kind), **changes)
    mpc = TubeMpc(PARAMS, W, config)
    mpc.prepare([SPEED])
    return mpc


def _random_cycles(n: int, seed: int, design) -> list[tuple[np.ndarray, float, float]]:
    """Measured error states, curvatures and last commands, some with constraints binding."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        kappa = rng.uniform(-0.006, 0.006)
        ss = steady_state(design.model, kappa)
        dx = rng.normal(size=4) * [0.15, 0.2, 0.01, 0.05]
        last = ss.steering_rad + float(design.K[0] @ dx) + rng.normal() * 0.01
        out.append((ss.state + dx, kappa, last))
    return out


def _check_constraints(result, design, config, x_meas, kappa, last, tol=1e-6) -> None:
    """Every constraint of eq. 23 holds for the returned plan, the soft ones up to the slack."""
    states, inputs = result.nominal_states, result.nominal_inputs
    Ad, Bd = design.discrete.Ad, design.discrete.Bd[:, 0]
    for i in range(config.horizon):
        np.testing.assert_allclose(states[i + 1], Ad @ states[i] + Bd * inputs[i], atol=1e-6)
    ss = result.steady_state
    dx = np.asarray(x_meas, dtype=float) - ss.state
    if design.tube is TubeKind.NONE:
        np.testing.assert_allclose(states[0], dx, atol=1e-6)
    else:
        # dx_0 in dx_meas (+) (-Z): dx_meas - dx_0 in Z
        assert design.tube_set.gauge(dx - states[0]) <= 1.0 + 1e-5
    s = result.slack
    assert np.all(np.abs(states[:-1, 0]) <= design.lateral_error_bar_m + s.lateral_error_m + tol)
    psi_bar = design.heading_error_bar_rad + s.heading_error_rad
    assert np.all(np.abs(states[:-1, 2]) <= psi_bar + tol)
    road = SPEED**2 * kappa
    a_dev = states[:-1] @ design.C + design.D * inputs
    abar = design.lateral_acceleration_bar_mps2 + s.lateral_acceleration_mps2 + 1e-5
    assert np.all(a_dev <= abar - road) and np.all(a_dev >= -abar - road)
    u_hi = design.steering_bar_rad - ss.steering_rad
    assert np.all(inputs <= u_hi + tol)
    assert np.all(inputs >= u_hi - 2 * design.steering_bar_rad - tol)
    assert np.all(np.abs(np.diff(inputs)) <= design.rate_bar_rad + tol)
    Xf = design.terminal_set
    assert np.all(Xf.H @ states[-1] <= Xf.b * (1 + s.terminal) + tol)
    assert abs(result.delta_feedback_rad - last) <= design.rate_step_rad + s.applied_rate_rad + tol


def _check_against_reference(mpc: TubeMpc, cycles, tol_rad: float) -> int:
    """Each cycle solved, equal to the tight Clarabel solution, every constraint holding."""
    d = mpc.design(SPEED)
    cvx = CvxpyMpc(d, mpc.config)
    active_seen = 0
    for x, kappa, last in cycles:
        r = mpc.solve(x, SPEED, kappa, last)
        assert r.status is SolveStatus.SOLVED and not r.fallback
        dx = x - r.steady_state.state
        ref, _, inputs = cvx.solve(dx, r.steady_state.steering_rad, SPEED**2 * kappa, last,
                                   solver="CLARABEL", **CLARABEL_TIGHT)
        assert r.delta_feedback_rad == pytest.approx(ref, abs=tol_rad)
        np.testing.assert_allclose(r.nominal_inputs, inputs, atol=10 * tol_rad)
        _check_constraints(r, d, mpc.config, x, kappa, last)
        active_seen += r.active.any
    return active_seen


@pytest.mark.parametrize("case", ["paper", "none"])
def test_osqp_matches_an_interior_point_solver_and_every_constraint_holds(case: str) -> None:
    kind, W = CASES[case]
    mpc = _mpc(kind, W, solver="osqp", osqp=TIGHT, iteration_budget=TIGHT.max_iter)
    cycles = _random_cycles(25, seed=5, design=mpc.design(SPEED))
    assert _check_against_reference(mpc, cycles, tol_rad=2e-6) > 0, "some constraint must bind"


@pytest.mark.parametrize("case", list(CASES))
def test_daqp_matches_an_interior_point_solver_and_every_constraint_holds(case: str) -> None:
    kind, W = CASES[case]
    # cold starts of the rigorous QP take up to ~17 ms here: accuracy, not the time bound
    mpc = _mpc(kind, W, solver="daqp", daqp_time_limit_s=0.0)
    cycles = _random_cycles(25, seed=6, design=mpc.design(SPEED))
    assert _check_against_reference(mpc, cycles, tol_rad=1e-7) > 0, "some constraint must bind"


@pytest.mark.parametrize("case", ["paper", "none"])
def test_default_osqp_settings_are_accurate_enough(case: str) -> None:
    kind, W = CASES[case]
    mpc = _mpc(kind, W, solver="osqp")
    d = mpc.design(SPEED)
    cvx = CvxpyMpc(d, mpc.config)
    for x, kappa, last in _random_cycles(20, seed=5, design=d):
        r = mpc.solve(x, SPEED, kappa, last)
        assert r.status is SolveStatus.SOLVED
        ref, _, _ = cvx.solve(x - r.steady_state.state, r.steady_state.steering_rad,
                              SPEED**2 * kappa, last, solver="CLARABEL", **CLARABEL_TIGHT)
        assert abs(r.delta_feedback_rad - ref) < 1e-3   # rad; eps 1e-3, usually polished exact


def test_osqp_on_the_rigorous_qp_is_right_or_says_it_fell_back() -> None:
    """Measured: OSQP often fails to converge on the rigorous QP (hundreds of generator
    coefficients); every such cycle must be reported and fall back, never pass as solved."""
    kind, W = CASES["rigorous"]
    mpc = _mpc(kind, W, solver="osqp")
    d = mpc.design(SPEED)
    cvx = CvxpyMpc(d, mpc.config)
    solved = failed = 0
    for x, kappa, last in _random_cycles(15, seed=5, design=d):
        r = mpc.solve(x, SPEED, kappa, last)
        if r.fallback:
            failed += 1
            assert r.status is not SolveStatus.SOLVED and math.isfinite(r.delta_feedback_rad)
            continue
        solved += 1
        ref, _, _ = cvx.solve(x - r.steady_state.state, r.steady_state.steering_rad,
                              SPEED**2 * kappa, last, solver="CLARABEL", **CLARABEL_TIGHT)
        assert abs(r.delta_feedback_rad - ref) < 1e-3
    assert solved > 0 and failed > 0


def test_the_activity_read_later_is_that_of_its_own_cycle() -> None:
    """Active constraints and slack are worked out on first use, after later cycles have
    rewritten the QP's bounds: they must still be those of the cycle that produced them."""
    kind, W = CASES["paper"]
    cycles = _random_cycles(12, seed=7, design=_mpc(kind, W).design(SPEED))
    eager, lazy = _mpc(kind, W), _mpc(kind, W)
    read_at_once = []
    for x, kappa, last in cycles:
        r = eager.solve(x, SPEED, kappa, last)
        read_at_once.append((r.active, r.slack))
    kept = [lazy.solve(x, SPEED, kappa, last) for x, kappa, last in cycles]
    assert [(r.active, r.slack) for r in kept] == read_at_once
    assert any(a.any for a, _ in read_at_once), "some constraint must bind"


def test_daqp_stopped_by_its_time_limit_falls_back_and_says_so() -> None:
    """The active-set method's real-time bound: a QP not solved within the time limit is not
    passed as solved (the rigorous QP, hundreds of generator coefficients, against 1 us)."""
    kind, W = CASES["rigorous"]
    mpc = _mpc(kind, W, daqp_time_limit_s=1e-6)
    results = [mpc.solve(x, SPEED, kappa, last)
               for x, kappa, last in _random_cycles(10, seed=5, design=mpc.design(SPEED))]
    stopped = [r for r in results if r.status is SolveStatus.TIME_LIMIT]
    assert stopped, [r.status for r in results]
    assert all(r.fallback and math.isfinite(r.delta_feedback_rad) for r in stopped)


def test_terminal_weight_satisfies_the_decrease_condition() -> None:
    d = design_speed_point(PARAMS, DisturbanceBox(), MpcConfig(), SPEED)
    K = d.K[0]
    stage = d.Q + np.outer(d.S, K) + np.outer(K, d.S) + d.R * np.outer(K, K)
    # V_f(A_K x) + l(x, K x) = V_f(x): the paper's condition (2) with equality
    np.testing.assert_allclose(d.A_K.T @ d.P @ d.A_K + stage, d.P, rtol=1e-9, atol=1e-9)
    assert np.max(np.abs(np.linalg.eigvals(d.A_K))) < 1.0


def test_without_active_constraints_tube_and_conventional_give_the_same_input() -> None:
    tube = _mpc(TubeKind.PAPER, DisturbanceBox(), solver="osqp", osqp=TIGHT,
                iteration_budget=TIGHT.max_iter)
    conv = _mpc(TubeKind.NONE, DisturbanceBox(), solver="osqp", osqp=TIGHT,
                iteration_budget=TIGHT.max_iter)
    d = tube.design(SPEED)
    for dx in ([0.01, 0.0, 0.0, 0.0], [0.0, 0.01, 0.0, 0.0], [-0.01, 0.0, 0.0005, 0.001]):
        dx = np.array(dx)
        last = float(d.K[0] @ dx)
        a, b = tube.solve(dx, SPEED, 0.0, last), conv.solve(dx, SPEED, 0.0, last)
        assert not a.active.any and not b.active.any
        assert a.delta_feedback_rad == pytest.approx(b.delta_feedback_rad, abs=1e-6)
        # and both are the LQR law
        assert a.delta_feedback_rad == pytest.approx(last, abs=1e-6)


def test_activity_and_slack_are_reported() -> None:
    mpc = _mpc(TubeKind.NONE, DisturbanceBox())
    d = mpc.design(SPEED)
    # a tight bend: the steady lateral acceleration alone exceeds 0.4 g
    kappa = 5.0 / SPEED**2
    ss = steady_state(d.model, kappa)
    r = mpc.solve(ss.state, SPEED, kappa, ss.steering_rad)
    assert r.active.lateral_acceleration and r.slack.lateral_acceleration_mps2 > 0.5
    assert not r.active.lateral_error
    # far off the lane
    r = mpc.solve(np.array([1.3, 0.0, 0.0, 0.0]), SPEED, 0.0, 0.0)
    assert r.active.lateral_error and r.slack.lateral_error_m > 0.2
    # a last command far from what the law wants: the applied rate binds
    r = mpc.solve(np.array([0.05, 0.0, 0.0, 0.0]), SPEED, 0.0, 0.2)
    assert r.active.applied_rate


def test_applied_command_moves_at_most_one_rate_step() -> None:
    mpc = _mpc(TubeKind.PAPER, DisturbanceBox())
    step = mpc.design(SPEED).rate_step_rad
    x = np.array([0.3, 0.0, 0.0, 0.0])
    last = 0.0
    # OSQP's eps 1e-3 (in units of the rate step) allows a violation of about a percent
    for _ in range(30):
        r = mpc.solve(x, SPEED, 0.0, last)
        assert abs(r.delta_feedback_rad - last) <= 1.01 * step + r.slack.applied_rate_rad
        assert r.slack.applied_rate_rad == 0.0
        last = r.delta_feedback_rad
    # with the preview share of eq. 36 the blended command is the rate-limited one
    ff, weight = 0.01, 0.7
    r = mpc.solve(x, SPEED, 0.0, last, feedforward_rad=ff, feedback_weight=weight)
    assert abs(weight * r.delta_feedback_rad + ff - last) <= 1.01 * step


def test_non_finite_input_falls_back_on_the_shifted_plan() -> None:
    mpc = _mpc(TubeKind.PAPER, DisturbanceBox())
    d = mpc.design(SPEED)
    x = np.array([0.2, 0.05, 0.01, 0.0])
    good = mpc.solve(x, SPEED, 0.0, 0.0)
    assert not good.fallback
    # NaN curvature: the plan shifted by one step, with the K feedback on the measurement
    r = mpc.solve(x, SPEED, math.nan, good.delta_feedback_rad)
    assert r.status is SolveStatus.NON_FINITE_INPUT and r.fallback
    expected = float(d.K[0] @ (x - good.nominal_states[1])) + good.nominal_inputs[1]
    assert r.delta_feedback_rad == pytest.approx(expected, abs=1e-12)
    np.testing.assert_allclose(r.nominal_states[0], good.nominal_states[1])
    # a NaN state: no feedback term, the next nominal input of the plan
    r2 = mpc.solve(np.array([math.nan, 0.0, 0.0, 0.0]), SPEED, 0.0, 0.0)
    assert r2.fallback and r2.delta_feedback_rad == pytest.approx(good.nominal_inputs[2])
    for bad in (np.array([0.0, 0.0]), np.array([math.inf, 0, 0, 0])):
        r3 = mpc.solve(bad, SPEED, 0.0, 0.0)
        assert r3.status is SolveStatus.NON_FINITE_INPUT and math.isfinite(r3.delta_feedback_rad)
    r4 = mpc.solve(x, math.nan, 0.0, 0.0)
    assert r4.status is SolveStatus.NON_FINITE_INPUT and math.isfinite(r4.delta_feedback_rad)


def test_iterations_over_budget_fall_back_on_the_terminal_law() -> None:
    mpc = _mpc(TubeKind.PAPER, DisturbanceBox(), iteration_budget=1)
    d = mpc.design(SPEED)
    kappa = 0.002
    ss = steady_state(d.model, kappa)
    dx = np.array([0.3, 0.1, 0.01, 0.0])
    r = mpc.solve(ss.state + dx, SPEED, kappa, 0.0)
    assert r.status is SolveStatus.OVER_BUDGET and r.fallback and r.iterations > 1
    # no previous plan: the plan is the origin, so delta = delta_ss + K dx
    assert r.delta_feedback_rad == pytest.approx(ss.steering_rad + float(d.K[0] @ dx), abs=1e-12)


def test_speed_scheduling_uses_prepared_points_without_building() -> None:
    mpc = TubeMpc(PARAMS, DisturbanceBox(), MpcConfig())
    mpc.prepare([22.2, 10.0])
    built = dict(mpc.build_times_s)
    # each speed brings its nearest grid point and the two beside it
    assert sorted(built) == [9.5, 10.0, 10.5, 21.5, 22.0, 22.5]
    r = mpc.solve(np.zeros(4), 22.2, 0.0, 0.0)
    assert r.grid_speed_mps == 22.0 and mpc.build_times_s == built
    r = mpc.solve(np.zeros(4), 9.8, 0.0, 0.0)
    assert r.grid_speed_mps == 10.0 and mpc.build_times_s == built
    # far from every prepared point: nothing is built in the loop, the nearest built point is
    # used, and covers() tells the node that the speed is out of the prepared range
    assert mpc.covers(22.9) and not mpc.covers(1.0) and not mpc.covers(16.0)
    r = mpc.solve(np.zeros(4), 1.0, 0.0, 0.0)
    assert r.grid_speed_mps == 9.5 and mpc.build_times_s == built


def test_before_prepare_points_are_built_on_demand() -> None:
    mpc = TubeMpc(PARAMS, DisturbanceBox(), MpcConfig())
    r = mpc.solve(np.zeros(4), 1.0, 0.0, 0.0)
    assert r.grid_speed_mps == 3.0 and list(mpc.build_times_s) == [3.0] and mpc.covers(30.0)


@pytest.mark.parametrize("speed", [3.0, 40.0])
def test_design_exists_at_the_ends_of_the_grid(speed: float) -> None:
    d = design_speed_point(PARAMS, DisturbanceBox(), MpcConfig(), speed)
    assert d.terminal_set.n_halfspaces >= 8
    assert d.steering_bar_rad > 0 and d.lateral_acceleration_bar_mps2 > 0


@pytest.mark.parametrize("changes, field", [
    ({"horizon": 0}, "horizon"),
    ({"iteration_budget": 5000}, "iteration_budget"),
    ({"solver": "gurobi"}, "solver"),
    ({"daqp_time_limit_s": -1.0}, "daqp_time_limit_s"),
    ({"tube": "robust"}, "tube"),
    ({"terminal_curvature_fraction": 1.0}, "terminal_curvature_fraction"),
])
def test_bad_configuration_is_refused_naming_the_field(changes: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        MpcConfig(**changes)


def test_a_grid_point_that_cannot_be_built_falls_back_and_is_not_retried() -> None:
    big = DisturbanceBox((0.3, 0.1, 0.2, 0.1))
    mpc = TubeMpc(PARAMS, big, MpcConfig())
    with pytest.raises(ValueError, match="is empty"):
        mpc.prepare([SPEED])
    for _ in range(3):
        r = mpc.solve(np.array([0.1, 0.0, 0.0, 0.0]), SPEED, 0.0, 0.01)
        assert r.status is SolveStatus.SOLVER_ERROR and r.fallback
        assert "is empty" in r.detail and r.delta_feedback_rad == 0.01
    assert mpc.build_times_s == {}


def test_the_bounds_are_the_documented_rows_at_any_parameters() -> None:
    """QpLayout.bounds(p): the initial condition, the road-shifted a_y bound, the delta_ss
    shifted input bound and the applied rate, as the layout's docstring writes them; every
    other row keeps its set-up bound."""
    mpc = _mpc(TubeKind.PAPER, DisturbanceBox())
    lay, d = mpc.layout(SPEED), mpc.design(SPEED)
    rng = np.random.default_rng(5)
    for _ in range(20):
        dx = rng.normal(size=4) * [0.2, 0.3, 0.02, 0.05]
        ss, road, last, ff, w = rng.normal(size=5) * [0.02, 2.0, 0.05, 0.01, 0.1]
        w = 0.7 + abs(w)
        lo, hi = lay.bounds(lay.parameters(list(dx), ss, road, last, ff, w))
        np.testing.assert_allclose(lo[lay.rows_init], dx, rtol=0, atol=1e-15)
        np.testing.assert_allclose(hi[lay.rows_init], dx, rtol=0, atol=1e-15)
        abar = d.lateral_acceleration_bar_mps2
        np.testing.assert_allclose(lo[lay.rows_ay_lo_arr], (-abar - road) / lay.scale_ay)
        np.testing.assert_allclose(hi[lay.rows_ay_hi_arr], (abar - road) / lay.scale_ay)
        assert np.all(hi[lay.rows_ay_lo_arr] == np.inf)
        assert np.all(lo[lay.rows_ay_hi_arr] == -np.inf)
        sbar = d.steering_bar_rad
        np.testing.assert_allclose(lo[lay.rows_u], (-sbar - ss) / lay.scale_u)
        np.testing.assert_allclose(hi[lay.rows_u], (sbar - ss) / lay.scale_u)
        ref = ((last - ff) / w - ss - float(d.K[0] @ dx)) / lay.scale_rate
        assert lo[lay.rows_applied[0]] == pytest.approx(ref - 1.0 / w, abs=1e-12)
        assert hi[lay.rows_applied[1]] == pytest.approx(ref + 1.0 / w, abs=1e-12)
        fixed = np.setdiff1d(np.arange(lo.size), np.concatenate(
            [lay.rows_init, lay.rows_ay_lo_arr, lay.rows_ay_hi_arr, lay.rows_u,
             lay.rows_applied]))
        np.testing.assert_array_equal(lo[fixed], lay.l[fixed])
        np.testing.assert_array_equal(hi[fixed], lay.u[fixed])


@pytest.mark.parametrize("case", ["paper", "none"])
def test_the_condensed_qp_data_are_the_layout_s_rows_with_the_states_eliminated(case) -> None:
    """DAQP's bounds, cost and eliminated states from one matrix product equal the condensing
    worked out directly: the states from the equality rows, the inequality rows' bounds less
    the states' share, each simple bound divided by its coefficient."""
    kind, W = CASES[case]
    mpc = _mpc(kind, W)
    problem = mpc._problem(mpc._scheduled(SPEED))
    lay, backend = problem.layout, problem.backend
    A, P = lay.A.toarray(), lay.P_dense
    nx = lay.ix_u
    eq = np.concatenate([np.arange(lay.n_dynamics), lay.rows_init])
    ineq = np.setdiff1d(np.arange(A.shape[0]), eq)
    rng = np.random.default_rng(8)
    for _ in range(10):
        p = lay.parameters(list(rng.normal(size=4) * 0.1), 0.01, 1.5, 0.02, 0.0, 1.0)
        lower, upper, f, x_free = backend.qp_data(p)
        lo, hi = lay.bounds(p)
        x_direct = np.linalg.solve(A[eq][:, :nx], lo[eq])
        np.testing.assert_allclose(x_free, x_direct, atol=1e-12)
        np.testing.assert_allclose(f, backend.M.T @ (P[:, :nx] @ x_direct + lay.q), atol=1e-9)
        Ac = A[ineq] @ backend.M
        shift = A[ineq][:, :nx] @ x_direct
        rows_lo = np.clip(lo[ineq] - shift, -1e30, 1e30)
        rows_hi = np.clip(hi[ineq] - shift, -1e30, 1e30)
        n_var = backend.n_var
        # each simple bound is a one-variable row's bounds over its coefficient (swapped where
        # the coefficient is negative)
        single = np.count_nonzero(np.abs(Ac) > 1e-14, axis=1) == 1
        for j in range(n_var):
            candidates = []
            for r in np.flatnonzero(single & (np.abs(Ac[:, j]) > 1e-14)):
                a, b = np.array([rows_lo[r], rows_hi[r]]) / Ac[r, j]
                candidates.append((min(a, b), max(a, b)))
            assert any(lower[j] == pytest.approx(np.clip(a, -1e30, 1e30), abs=1e-9)
                       and upper[j] == pytest.approx(np.clip(b, -1e30, 1e30), abs=1e-9)
                       for a, b in candidates), j
        # every general row of DAQP is one of the layout's rows, with the same bounds
        pairs = {(round(a, 9), round(b, 9)) for a, b in zip(rows_lo, rows_hi, strict=True)}
        for a, b in zip(lower[n_var:], upper[n_var:], strict=True):
            assert (round(a, 9), round(b, 9)) in pairs
        # and at the solution every layout row holds: l <= A z <= u
        raw = backend.solve(p)
        z = raw.primal()
        Az = A @ z
        assert np.all(Az >= np.maximum(lo, -1e30) - 1e-6)
        assert np.all(Az <= np.minimum(hi, 1e30) + 1e-6)


def test_parameters_that_overflow_fall_back_instead_of_a_nan_qp() -> None:
    mpc = _mpc(TubeKind.PAPER, DisturbanceBox())
    x = np.array([0.1, 0.0, 0.0, 0.0])
    r = mpc.solve(x, SPEED, 0.0, 0.0, feedforward_rad=0.0, feedback_weight=1e-320)
    assert r.status is SolveStatus.NON_FINITE_INPUT and r.fallback
    assert math.isfinite(r.delta_feedback_rad)


def test_an_mpc_result_takes_every_field_with_its_defaults_and_stays_frozen():
    """MpcResult (a NamedTuple) takes every field in order, by position and by name, keeps its
    defaults and stays frozen; its activity is worked out once, when first asked."""
    names = list(MpcResult._fields)
    params = inspect.signature(MpcResult).parameters
    assert list(params) == names
    assert {n: p.default for n, p in params.items()
            if p.default is not inspect.Parameter.empty} == MpcResult._field_defaults
    mpc = TubeMpc(VehicleParams())
    result = mpc.solve(np.array([0.1, 0.0, 0.01, 0.0]), 20.0, 0.0, 0.0)
    values = {n: getattr(result, n) for n in names}
    by_position = MpcResult(*values.values())
    by_name = MpcResult(**values)
    for made in (by_position, by_name):
        assert all(getattr(made, name) is value for name, value in values.items())
        assert made.active == result.active and made.slack == result.slack
    defaults = MpcResult(*list(values.values())[:-2])
    assert defaults.detail == "" and not defaults.active.any and not defaults.slack.any
    with pytest.raises(AttributeError):
        by_name.delta_feedback_rad = 0.0  # type: ignore[misc]
    assert result.activity_of() is result.activity_of()  # worked out once
