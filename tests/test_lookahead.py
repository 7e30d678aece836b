"""The tubesteer profile's law: the actuator model, dead-time compensation, the QP's back ends,
and a short closed loop on the emulated car."""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np
import pytest

from controller.law.actuator_model import ActuatorModel, CommandHistory
from controller.law.lookahead_config import LookaheadConfig, LookaheadWeights
from controller.law.lookahead_model import lookahead_model
from controller.law.lookahead_mpc import (
    LookaheadMpc,
    free_stages,
    input_blocks,
    shift_indices,
)
from controller.law.lookahead_steering import LookaheadSteering, state_and_disturbance_covariance
from controller.law.model import VehicleParams
from controller.law.mpc_config import TubeKind
from controller.law.path import ReferencePath
from controller.law.tyre_saturation import TyreSaturationConfig
from plant_emulator.actuator import ActuatorParams, actuator_step, initial_actuator_state

T = 0.02


def _commands(n: int) -> list[float]:
    rng = np.random.default_rng(3)
    return list(np.cumsum(rng.uniform(-0.004, 0.004, n)))


def test_the_lag_model_follows_the_plant_actuator_in_open_loop() -> None:
    """The controller's belief (dead time, lag) against the emulated EPS, commands every 20 ms."""
    plant = ActuatorParams()  # 0.05 s dead time, 0.08 s lag
    belief = ActuatorModel(dead_time_s=plant.dead_time_s, time_constant_s=plant.time_constant_s)
    law = LookaheadSteering(VehicleParams(), belief, LookaheadConfig(horizon=10))
    dt = 0.001
    act = initial_actuator_state(plant, dt)
    commands = _commands(100)
    worst = 0.0
    measured, measured_at = 0.0, 0.0
    for i in range(2000):
        t = i * dt
        if i % 20 == 0:
            u = commands[i // 20]
            law.sent(t, u)
        if i % 20 == 10:  # a SteeringStatus halfway between commands
            measured, measured_at = act.angle_rad, t
        if i % 20 == 19:
            predicted = law.wheel_angle_at(t + dt, measured, measured_at)
        act = actuator_step(act, u, plant, t, dt)
        if i % 20 == 19:
            worst = max(worst, abs(predicted - act.angle_rad))
    assert worst < 1e-6


def _delayed_plant(law: LookaheadSteering, step, road) -> tuple[list[float], dict]:
    """0.4 s of the linear plant behind the law's dead time, stepped at 1 ms (``step``) with
    the road's yaw rate ``road(t)`` [rad/s] at each step's ends, a command every 20 ms sent
    to the law too: the commands and the state at each ms."""
    z = np.array([0.1, 0.0, 0.01, 0.0, 0.0])
    commands = _commands(20)
    history = CommandHistory(1.0)
    states = {}
    for i in range(400):
        t = round(i * 0.001, 6)
        if i % 20 == 0:
            history.add(t, commands[i // 20])
            law.sent(t, commands[i // 20])
        states[i] = z.copy()
        u = history.applied_segments(t, t + 0.001, law.actuator.dead_time_s, 0.0)[0][1]
        z = step.step(z, u, road(t), road(t + 0.001), 0.0)
    return commands, states


def test_dead_time_compensation_is_exact_on_a_noise_free_delayed_plant() -> None:
    """The state the QP starts from is the one the delayed linear plant reaches a dead time on
    (linear tyres: no tyre forecast)."""
    vehicle, actuator = VehicleParams(), ActuatorModel(dead_time_s=0.05, time_constant_s=0.08)
    speed = 20.0
    law = LookaheadSteering(vehicle, actuator,
                            LookaheadConfig(horizon=10, tyre=TyreSaturationConfig(enabled=False)))
    model = lookahead_model(vehicle, law.config.grid.nearest(speed), actuator.time_constant_s)
    step = model.discrete(0.001)
    x = np.linspace(0.0, 400.0, 801)
    path = ReferencePath.from_points(x, np.zeros_like(x))
    commands, states = _delayed_plant(law, step, lambda t: 0.0)
    now_i = 300  # a cycle at 0.3 s: the state 50 ms on is states[350]
    cycle = law.step(0.3, states[now_i][:4], 0.0, states[now_i][4], 0.3, speed, path, 100.0,
                     commands[15])
    assert np.allclose(cycle.state_after_dead_time, states[now_i + 50], atol=1e-9)


def test_with_the_road_yaw_acceleration_dead_time_compensation_is_exact_in_a_clothoid() -> None:
    """As above, the road's curvature growing linearly along the path (a clothoid): the
    prediction over the dead time takes the road's yaw rate at each segment's two ends, as the
    delayed plant (stepped at 1 ms with the road's yaw rate at each step's ends) meets it."""
    vehicle, actuator = VehicleParams(), ActuatorModel(dead_time_s=0.05, time_constant_s=0.08)
    speed = 20.0
    law = LookaheadSteering(vehicle, actuator,
                            LookaheadConfig(horizon=10, tyre=TyreSaturationConfig(enabled=False),
                                            road_yaw_acceleration=True))
    model = lookahead_model(vehicle, law.config.grid.nearest(speed), actuator.time_constant_s,
                            road_yaw_acceleration=True)
    step = model.discrete(0.001)
    s = np.linspace(0.0, 400.0, 801)
    heading = 1e-5 * s**2  # the curvature 2e-5 s [1/m]: 0.004 at 200 m
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(
        0.5 * np.column_stack([np.cos(heading[:-1]), np.sin(heading[:-1])]), axis=0)])
    path = ReferencePath.from_points(xy[:, 0], xy[:, 1])
    s_now = 100.0  # the car's arc length at the cycle (0.3 s); it moved at the speed

    def road(t: float) -> float:
        return speed * float(np.interp(s_now + speed * (t - 0.3), path.s_m, path.curvature_1pm))

    commands, states = _delayed_plant(law, step, road)
    now_i = 300
    cycle = law.step(0.3, states[now_i][:4], 0.0, states[now_i][4], 0.3, speed, path, s_now,
                     commands[15])
    assert np.allclose(cycle.state_after_dead_time, states[now_i + 50], atol=1e-9)
    assert abs(road(0.35) - road(0.3)) > 1e-4  # the road turns within the dead time


def test_daqp_and_osqp_solve_the_same_qp() -> None:
    vehicle, actuator = VehicleParams(), ActuatorModel()
    plans = {}
    for solver in ("daqp", "osqp"):
        mpc = LookaheadMpc(vehicle, actuator, LookaheadConfig(solver=solver))
        r = 22.0 * np.full(mpc.config.horizon + 1, 0.008)
        result = mpc.solve(np.array([0.3, 0.0, 0.02, 0.0, 0.01]), r, -0.5, 0.02, 22.0)
        assert not result.fallback
        plans[solver] = result.nominal_inputs
    # the command to the quantum; the plan's far stages to OSQP's accuracy (eps 1e-3 of the
    # scaled problem: a few mrad there, where the cost is flat)
    assert abs(plans["daqp"][0] - plans["osqp"][0]) < 1e-4
    assert np.max(np.abs(plans["daqp"] - plans["osqp"])) < 1e-2


def test_a_solution_is_carried_one_stage_on() -> None:
    v, y = shift_indices(np.eye(4), 2)
    # inputs u0..u3 then the slack; duals: 4 input bounds, the slack's, 4 rate rows, 2 + 2 a_y
    assert v.tolist() == [1, 2, 3, 3, 4]
    assert y.tolist() == [1, 2, 3, 3, 4, 6, 7, 8, 8, 10, 10, 12, 12]
    # 7 stages, 3 inputs of their own then blocks of 2: v3 holds stages 3-4, v4 stages 5-6
    blocks = input_blocks(LookaheadConfig(horizon=7, single_input_stages=3,
                                          input_block_stages=2))
    assert blocks.argmax(axis=1).tolist() == [0, 1, 2, 3, 3, 4, 4]
    v, y = shift_indices(blocks, 3)
    assert v.tolist() == [1, 2, 3, 3, 4, 5]
    # 5 variable bounds, the slack's, 5 rate rows (one per variable), 3 + 3 a_y rows
    assert y.tolist() == [1, 2, 3, 3, 4, 5, 7, 8, 9, 9, 10, 12, 13, 13, 15, 16, 16]


def _osqp_closed_loop(carry_on: bool) -> tuple[list[float], int]:
    """The tubesteer QP alone in closed loop on its own model through a curve's entry: the
    commands and OSQP's iterations, started one stage on from each last solution or not."""
    vehicle, actuator = VehicleParams(), ActuatorModel()
    mpc = LookaheadMpc(vehicle, actuator, LookaheadConfig(solver="osqp"))
    speed = 22.0
    step = lookahead_model(vehicle, speed, actuator.time_constant_s).discrete(T)
    z, u, commands, iterations = np.zeros(5), 0.0, [], 0
    for k in range(120):
        kappa = 0.008 * np.clip((k + np.arange(mpc.config.horizon + 1) - 30) / 40, 0.0, 1.0)
        if not carry_on:
            mpc._solution = None  # each solve warm-started from the last solve as it was
        result = mpc.solve(z, speed * kappa, 0.0, u, speed)
        assert not result.fallback
        u = result.delta_feedback_rad
        commands.append(u)
        iterations += result.iterations
        z = step.Ad @ z + step.Bu * u + step.Br * speed * kappa[0]
    return commands, iterations


def test_osqp_started_one_stage_on_needs_fewer_iterations_for_the_same_commands() -> None:
    on, on_iterations = _osqp_closed_loop(carry_on=True)
    off, off_iterations = _osqp_closed_loop(carry_on=False)
    assert np.max(np.abs(np.subtract(on, off))) < 2e-3  # eps 1e-3: the same plan, to OSQP
    assert on_iterations < 0.8 * off_iterations


def test_the_plan_respects_the_angle_and_the_rate() -> None:
    mpc = LookaheadMpc(VehicleParams(), ActuatorModel(), LookaheadConfig())
    cfg = mpc.config
    r = 15.0 * np.full(cfg.horizon + 1, 0.05)  # a demand far beyond the limits
    result = mpc.solve(np.array([-2.0, 0.0, -0.2, 0.0, 0.0]), r, 0.0, 0.0, 15.0)
    plan = np.concatenate([[0.0], result.nominal_inputs])
    step = cfg.steering_rate_max_radps * cfg.sample_time_s
    assert np.max(np.abs(np.diff(plan))) <= step + 1e-7
    assert np.max(np.abs(plan)) <= cfg.steering_angle_max_rad + 1e-9


def test_blocked_inputs_hold_within_a_block_and_keep_the_rate_between() -> None:
    config = LookaheadConfig(horizon=40, single_input_stages=20, input_block_stages=2)
    mpc = LookaheadMpc(VehicleParams(), ActuatorModel(), config)
    r = 15.0 * np.full(config.horizon + 1, 0.05)  # beyond the rate limit: every step at it
    result = mpc.solve(np.array([-2.0, 0.0, -0.2, 0.0, 0.0]), r, 0.0, 0.0, 15.0)
    plan = result.nominal_inputs
    assert plan.size == 40
    assert np.all(plan[20::2] == plan[21::2])  # stages 20-21, 22-23, ... share an input
    step = config.steering_rate_max_radps * config.sample_time_s
    assert np.max(np.abs(np.diff(np.concatenate([[0.0], plan])))) <= step + 1e-7
    design = mpc.design_at(15.0)
    assert design.blocks.shape == (40, 30)
    # a_y bounded at each single input's stage after the free ones, then at each block's end
    free = free_stages(ActuatorModel(), T)
    assert design.ay_stages.tolist() == list(range(free + 1, 21)) + list(range(22, 41, 2))


def test_a_blocked_input_takes_the_tightest_angle_bound_of_its_stages() -> None:
    """The rigorous tube's angle margin grows along the horizon: a variable held over two
    stages is bounded by the later, tighter one."""
    config = LookaheadConfig(horizon=20, single_input_stages=10, input_block_stages=2,
                             tube=TubeKind.RIGOROUS)
    design = LookaheadMpc(VehicleParams(), ActuatorModel(), config).design_at(20.0)
    stage_bound = config.steering_angle_max_rad - design.margin_angle
    assert np.all(np.diff(stage_bound) <= 0.0) and stage_bound[-1] < stage_bound[0]
    expected = [stage_bound[:10].tolist() + stage_bound[11::2].tolist()]
    np.testing.assert_allclose(design.upper_fixed[:15], expected[0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(design.lower_fixed[:15], -np.array(expected[0]), rtol=0,
                               atol=1e-15)


def test_a_non_finite_state_falls_back_to_holding_the_last_command() -> None:
    mpc = LookaheadMpc(VehicleParams(), ActuatorModel(), LookaheadConfig())
    r = np.zeros(mpc.config.horizon + 1)
    result = mpc.solve(np.array([math.nan, 0.0, 0.0, 0.0, 0.0]), r, 0.0, 0.01, 20.0)
    assert result.fallback
    assert result.delta_feedback_rad == pytest.approx(0.01)


def test_free_stages_follow_the_actuator_lag() -> None:
    assert free_stages(ActuatorModel(time_constant_s=0.08), T) == 3
    assert free_stages(ActuatorModel(time_constant_s=0.2), T) == 7
    assert free_stages(ActuatorModel(time_constant_s=0.01), T) == 1


@pytest.mark.parametrize(("profile", "bound_m"), [("tubesteer", 0.05), ("paper", 0.3)])
def test_a_short_closed_loop_run_of_each_profile_tracks(profile: str, bound_m: float) -> None:
    """60 km/h on mu 0.4, the nominal car, in lockstep (deterministic): the tubesteer profile
    tracks within 5 cm (paper profile: 0.248 m)."""
    from hil.harness import RunSpec, run_lockstep
    from hil.report import run_metrics
    from hil.scenario import load_scenario

    data = run_lockstep(load_scenario("paper_60kph_mu04_nominal"), RunSpec(profile=profile))
    m = run_metrics(data)
    assert m["max_abs_e_y_m"] <= bound_m
    assert m["max_abs_command_rate_degps"] <= 15.0 + 1e-9


def test_at_the_friction_limit_the_filter_keeps_the_gyro() -> None:
    """80 km/h on mu 0.48 and a 0.068 bank, a 1138 kg car (a run of the robustness campaign):
    the lane change takes both axles to their limit, where the linear yaw model is wrong for a
    second. With the gyro locked out by a hard gate the disturbance estimate froze with the
    wrong sign and the robust controller ran 0.53 m wide; fused on the gate's edge, 0.08 m."""
    from hil.harness import RunSpec, run_lockstep
    from hil.report import run_metrics
    from hil.scenario import load_scenario, with_values

    scenario = with_values(load_scenario("paper_80kph_mu06_nominal"), {
        "vehicle.mass_kg": 1137.6, "road.friction": 0.4797, "road.bank_tan": 0.0679,
        "sensors.seed": 1271144645, "duration_s": 5.0})
    m = run_metrics(run_lockstep(scenario, RunSpec(profile="tubesteer")))
    assert m["max_abs_e_y_m"] <= 0.15
    assert m["max_abs_command_rate_degps"] <= 15.0 + 1e-9


def test_slack_is_zero_where_the_hard_qp_is_feasible() -> None:
    """The car outside a curve that asks for the whole 0.4 g: the a_y rows bind, but holding
    the road's demand is feasible, so the exact penalty leaves the slack at zero (a quadratic
    penalty alone would trade some slack for tracking)."""
    vehicle, actuator = VehicleParams(), ActuatorModel()
    slack = {}
    for rho in (10.0, 1e-6):
        cfg = LookaheadConfig(weights=LookaheadWeights(slack_linear_weight=rho),
                              tyre=TyreSaturationConfig(enabled=False))
        mpc = LookaheadMpc(vehicle, actuator, cfg)
        design = mpc.design_at(22.0)
        r = 22.0 * np.full(cfg.horizon + 1, 0.0081)
        z_ss, _ = design.steady_per_r
        z0 = z_ss * r[0] + np.array([-0.1, 0.0, 0.0, 0.0, 0.0])
        result = mpc.solve(z0, r, 0.0, float(z0[4]), 22.0)
        assert not result.fallback
        active, used = result.active, result.slack
        assert active.lateral_acceleration
        slack[rho] = used.lateral_acceleration_mps2
    assert slack[10.0] == 0.0
    assert slack[1e-6] > 0.0


@pytest.mark.parametrize("tube", [TubeKind.PROBABILISTIC, TubeKind.RIGOROUS])
def test_the_plan_keeps_the_tightened_a_y_bound_at_every_constrained_stage(
        tube: TubeKind) -> None:
    """The car outside a curve that asks for 0.25 g, with the filter's covariance: the plan's
    a_y (from the model's states, not the QP's rows) stays within 0.4 g less the tube's
    margin as the tube reports it, or the road's own demand where that is more, plus the slack
    if the QP needs one, at each constrained stage, and reaches it at one."""
    vehicle, actuator = VehicleParams(), ActuatorModel()
    cfg = LookaheadConfig(tube=tube, tyre=TyreSaturationConfig(enabled=False))
    mpc = LookaheadMpc(vehicle, actuator, cfg)
    speed = 22.0
    design = mpc.design_at(speed)
    r = speed * np.full(cfg.horizon + 1, 0.0051)
    z_ss, _ = design.steady_per_r
    z0 = z_ss * r[0] + np.array([-0.5, 0.0, 0.0, 0.0, 0.0])
    cov = np.diag([4e-4, 1e-3, 1e-5, 1e-4, 0.0, 4e-2])
    result = mpc.solve(z0, r, 0.0, float(z0[4]), speed, cov)
    assert not result.fallback
    margin = mpc.lateral_acceleration_margin(design, cov)
    stages = design.ay_stages
    assert result.tube_margin.lateral_acceleration_mps2 == pytest.approx(margin[stages[0] - 1])
    p = np.concatenate((z0, r, np.zeros(2 * (cfg.horizon + 1)), [float(z0[4]), 1.0]))
    v = result.nominal_inputs[design.blocks.argmax(axis=0)]
    states = (design.Su @ v + design.Zp @ p).reshape(cfg.horizon, 5)
    model = design.model
    ay = states @ model.Ca + model.ca_r * r[1:]
    bound = (np.maximum(cfg.lateral_acceleration_max_mps2 - margin, speed * np.abs(r[1:]))
             + result.slack.lateral_acceleration_mps2)
    assert np.all(np.abs(ay[stages - 1]) <= bound[stages - 1] + 1e-6)
    assert np.max(np.abs(ay[stages - 1]) - bound[stages - 1]) > -1e-3


def test_the_filter_s_share_of_the_margin_is_the_estimate_s_a_y_error_at_every_stage() -> None:
    """The output-feedback tube: the filter's error adds to the a_y of every stage as it is
    now, not carried through the ancillary law. Not knowing the car's lateral offset (which
    the a_y does not depend on) leaves W's share; not knowing d (which the a_y carries whole)
    adds z_q sd(d) in quadrature at every constrained stage; a lateral speed error adds its
    a_y row's share."""
    mpc = LookaheadMpc(VehicleParams(), ActuatorModel(), LookaheadConfig())
    design = mpc.design_at(22.0)
    zq = NormalDist().inv_cdf(mpc.config.quantile)
    w_share = mpc.lateral_acceleration_margin(design)
    offset_only = np.diag([0.05**2, 0.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(mpc.lateral_acceleration_margin(design, offset_only), w_share)
    d_only = np.diag([0.0, 0.0, 0.0, 0.0, 0.0, 0.2**2])
    np.testing.assert_allclose(mpc.lateral_acceleration_margin(design, d_only),
                               np.sqrt(w_share**2 + (zq * 0.2) ** 2))
    lateral_speed = np.diag([0.0, 0.03**2, 0.0, 0.0, 0.0, 0.0])
    share = zq * abs(design.model.Ca[1]) * 0.03
    np.testing.assert_allclose(mpc.lateral_acceleration_margin(design, lateral_speed),
                               np.sqrt(w_share**2 + share**2))
    # and the margin the solve takes at its first constrained stage is that one
    r = np.zeros(mpc.config.horizon + 1)
    result = mpc.solve(np.zeros(5), r, 0.0, 0.0, 22.0, d_only)
    assert result.tube_margin.lateral_acceleration_mps2 == pytest.approx(
        math.sqrt(w_share[design.ay_stages[0] - 1] ** 2 + (zq * 0.2) ** 2))


def test_the_mpc_s_disturbance_is_the_sum_of_the_filter_s_in_the_covariance() -> None:
    """The filter's tyre d and bank b both enter de_y: the MPC's d is their sum, its variance
    the sum's, and its covariance with the error states the sum of theirs."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(6, 6))
    P = a @ a.T
    cov = state_and_disturbance_covariance(P)
    sum_rows = np.zeros((6, 6))
    sum_rows[:4, :4] = np.eye(4)
    sum_rows[5, 4:] = 1.0
    np.testing.assert_allclose(cov, sum_rows @ P @ sum_rows.T)
    assert np.all(cov[4] == 0.0) and np.all(cov[:, 4] == 0.0)
    np.testing.assert_allclose(state_and_disturbance_covariance(P[:4, :4])[:4, :4], P[:4, :4])
    assert np.all(state_and_disturbance_covariance(P[:4, :4])[4:] == 0.0)


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_a_non_finite_covariance_falls_back_and_leaves_the_solver_whole(solver: str) -> None:
    """A NaN or infinite filter covariance is a bad input like a NaN state: the shifted plan,
    and the next solve with a good covariance solves (NaN bounds once poisoned OSQP's
    workspace for good)."""
    mpc = LookaheadMpc(VehicleParams(), ActuatorModel(), LookaheadConfig(solver=solver))
    r = np.zeros(mpc.config.horizon + 1)
    z0 = np.array([0.1, 0.0, 0.0, 0.0, 0.0])
    good = np.diag([1e-4, 1e-3, 1e-5, 1e-4, 0.0, 1e-2])
    assert not mpc.solve(z0, r, 0.0, 0.0, 20.0, good).fallback
    for bad in (math.nan, math.inf):
        cov = good.copy()
        cov[0, 0] = bad
        result = mpc.solve(z0, r, 0.0, 0.0, 20.0, cov)
        assert result.fallback and result.status.value == "non_finite_input"
        assert math.isfinite(result.delta_feedback_rad)
    again = mpc.solve(z0, r, 0.0, 0.0, 20.0, good)
    assert not again.fallback and again.status.value == "solved"


def _fine_step(model, z0: np.ndarray, u: float, r0: float, r1: float, d: float,
               dt: float, substeps: int = 2000, m: float = 0.0) -> np.ndarray:
    """RK4 of dz/dt = A z + Bu u + Br r(t) - e_(de_psi) dr/dt + Bd d + e_(de_psi) m, r linear
    over the step."""
    slope = (r1 - r0) / dt
    h = dt / substeps

    def f(t: float, z: np.ndarray) -> np.ndarray:
        dz = model.A @ z + model.Bu * u + model.Br * (r0 + slope * t) + model.Bd * d
        dz[3] += m - slope
        return dz

    z, t = z0.astype(float).copy(), 0.0
    for _ in range(substeps):
        k1 = f(t, z)
        k2 = f(t + h / 2, z + h / 2 * k1)
        k3 = f(t + h / 2, z + h / 2 * k2)
        k4 = f(t + h, z + h * k3)
        z, t = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), t + h
    return z


def test_the_road_yaw_acceleration_step_integrates_the_ramp_of_the_road() -> None:
    model = lookahead_model(VehicleParams(), 22.0, 0.08, road_yaw_acceleration=True)
    z0 = np.array([0.05, -0.1, 0.01, 0.02, 0.03])
    step = model.discrete(T)
    for r0, r1 in ((0.1, 0.1), (0.0, 0.05), (0.12, -0.03)):
        np.testing.assert_allclose(step.step(z0, 0.04, r0, r1, -0.3),
                                   _fine_step(model, z0, 0.04, r0, r1, -0.3, T),
                                   rtol=1e-9, atol=1e-12)
    # a step of no length moves de_psi by the road's change alone (the limit of short steps)
    jump = np.array([0.0, 0.0, 0.0, -0.05, 0.0])
    np.testing.assert_allclose(model.discrete(0.0).step(z0, 0.04, 0.0, 0.05, -0.3), z0 + jump,
                               atol=1e-15)
    np.testing.assert_allclose(model.discrete(1e-7).step(z0, 0.04, 0.0, 0.05, -0.3), z0 + jump,
                               atol=1e-6)


@pytest.mark.parametrize("ramps", [True, False])
def test_a_yaw_disturbance_enters_the_heading_rate_as_a_yaw_acceleration(ramps: bool) -> None:
    """The tyres' yaw shortfall m [rad/s^2], held over a step, integrates as the continuous
    model has it (on de_psi); steady cornering with it holds still."""
    model = lookahead_model(VehicleParams(), 22.0, 0.08, road_yaw_acceleration=ramps)
    z0 = np.array([0.05, -0.1, 0.01, 0.02, 0.03])
    r1 = 0.05 if ramps else 0.0
    np.testing.assert_allclose(model.discrete(T).step(z0, 0.04, 0.0, r1, -0.3, -0.4),
                               _fine_step(model, z0, 0.04, 0.0, r1, -0.3, T, m=-0.4),
                               rtol=1e-9, atol=1e-12)
    z_ss, u_ss = model.steady_state(0.1, -0.3, -0.4)
    dz = model.A @ z_ss + model.Bu * u_ss + model.Br * 0.1 + model.Bd * -0.3
    dz[3] += -0.4
    np.testing.assert_allclose(dz, 0.0, atol=1e-12)
    # a yaw shortfall in a curve takes more steering to hold it
    assert model.steady_state(0.1, 0.0, -0.4)[1] > model.steady_state(0.1, 0.0, 0.0)[1]


def test_the_plan_holds_the_steady_steering_of_a_yaw_disturbance() -> None:
    """A straight road, a steady yaw disturbance of -0.3 rad/s^2 at every stage and the car
    in the steady state that holds it: the plan keeps the steering that holds it (the QP's
    parameters carry m to every stage), and without m it would steer elsewhere."""
    mpc = LookaheadMpc(VehicleParams(), ActuatorModel(),
                       LookaheadConfig(tyre=TyreSaturationConfig(enabled=False)))
    speed = 22.0
    design = mpc.design_at(speed)
    z_ss, u_ss = design.model.steady_state(0.0, 0.0, -0.3)
    r = np.zeros(mpc.config.horizon + 1)
    held = mpc.solve(z_ss, r, 0.0, u_ss, speed, yaw_disturbances_radps2=-0.3)
    assert not held.fallback
    np.testing.assert_allclose(held.nominal_inputs, u_ss, atol=1e-6)
    assert held.steady_state.steering_rad == pytest.approx(u_ss)
    mpc.reset()
    unaware = mpc.solve(z_ss, r, 0.0, u_ss, speed)
    assert abs(unaware.nominal_inputs[-1] - u_ss) > 0.5 * abs(u_ss)


def test_with_the_road_yaw_acceleration_the_car_s_yaw_rate_is_continuous() -> None:
    """Steady cornering at the road's yaw rate r0, the command held, the road's yaw rate going
    to r1 over one stage: with the term, the car's yaw rate (de_psi + r) stays where the tyres
    hold it; the paper's constant-curvature model has it follow the road with no yaw moment."""
    speed, r0, r1 = 22.0, 0.10, 0.15

    def car_yaw_rate_change(ramps: bool) -> float:
        model = lookahead_model(VehicleParams(), speed, 0.08, road_yaw_acceleration=ramps)
        z_ss, u_ss = model.steady_state(r0, 0.0)
        step = model.discrete(T)
        # the paper's step holds r0 over the stage, and r1 over the next
        z1 = step.step(z_ss, u_ss, r0, r1, 0.0)
        z2 = step.step(z1, u_ss, r1, r1, 0.0)
        return float(z2[3] + r1 - (z_ss[3] + r0))

    assert abs(car_yaw_rate_change(True)) < 1e-9
    # two thirds of the way within 40 ms, with the command held
    assert car_yaw_rate_change(False) > 0.5 * (r1 - r0)


def test_with_the_road_yaw_acceleration_a_car_believed_as_it_is_tracks_closely() -> None:
    """A car with soft rear tyres (60 kN/rad per tyre: understeer gradient 0.0025), the
    controller believing it as it is, on the 3.5 m lane change at 80 km/h on mu 0.9 (2.8 m/s^2):
    0.015 m with the road's yaw acceleration in the filter and the MPC; 0.051 m without."""
    from dataclasses import replace

    from controller.node.params import profile_defaults
    from hil.harness import RunSpec, run_lockstep
    from hil.report import run_metrics
    from hil.scenario import with_values
    from tools.cars_unlike_the_belief import lane_change

    scenario = with_values(lane_change("Table 1's (K 0.0046)", 80.0),
                           {"road.friction": 0.9, "vehicle.cornering_stiffness_rear_npr": 59602.0})
    base = profile_defaults("tubesteer")
    setup = replace(base, vehicle=replace(base.vehicle, cornering_stiffness_rear_npr=59602.0),
                    lookahead=replace(base.lookahead, road_yaw_acceleration=True,
                                      understeer=replace(base.lookahead.understeer,
                                                         enabled=False)),
                    estimator=replace(base.estimator, road_yaw_acceleration=True))
    m = run_metrics(run_lockstep(scenario, RunSpec(), setup=setup))
    assert m["max_abs_e_y_m"] <= 0.03
    assert m["max_abs_command_rate_degps"] <= 15.0 + 1e-9


def test_a_lateral_step_faster_than_any_car_is_taken_within_the_a_y_bound() -> None:
    """The 1 m lateral step of the path over 5 m (up to 6 g asked) at 80 km/h on a dry road: the
    plan refuses what the tyres cannot do and moves the car over within the 0.4 g bound,
    without the overshoot of a plan that chased it (2.8 m and 6.9 m/s^2 when the tyre forecast
    took a - a_lin of the whole demand)."""
    from hil.harness import RunSpec, run_lockstep
    from hil.report import run_metrics
    from hil.scenario import load_scenario, with_values

    scenario = with_values(load_scenario("check_step_1m_60kph"), {"initial.speed_kmh": 80.0})
    m = run_metrics(run_lockstep(scenario, RunSpec()))
    assert m["max_abs_e_y_m"] <= 0.6
    assert m["max_abs_a_y_mps2"] <= 0.4 * 9.81 * 1.05
    assert m["stayed_on_road"]


def test_the_iso3888_1_gates_centreline_at_60_kmh_strikes_no_cone() -> None:
    """The ISO 3888-1 lane change on mu 1.0 along the gates' centreline (up to 0.85 g asked,
    its curvature changing faster than the EPS can follow): the model whose car yaws only as
    its tyres make it keeps every cone standing at 60 km/h; the constant-curvature model, whose
    car turns with the road, struck 4."""
    from hil.harness import RunSpec, run_lockstep
    from hil.report import run_metrics
    from hil.scenario import load_scenario

    m = run_metrics(run_lockstep(load_scenario("iso3888_1_60kph_mu1"), RunSpec()))
    assert m["corridors"]["cone_strikes"] == 0
    assert m["max_abs_command_rate_degps"] <= 15.0 + 1e-9


@pytest.mark.parametrize(("speed_kmh", "engaged"), [(170.0, True), (185.0, False)])
def test_the_tubesteer_profile_steers_up_to_180_kmh_and_not_beyond(speed_kmh, engaged) -> None:
    """The 3.5 m lane change of tools.cars_unlike_the_belief (2.8 m/s^2 at every speed) on the
    default car: at 170 km/h tracked as at 100 (the grid's top is 50 m/s); at 185 km/h the node
    does not engage and says why."""
    from controller.node.modes import FaultReason, Mode
    from hil.harness import RunSpec, run_lockstep
    from hil.report import run_metrics
    from tools.cars_unlike_the_belief import lane_change

    data = run_lockstep(lane_change("Table 1's (K 0.0046)", speed_kmh), RunSpec())
    modes = {c.mode for c in data.cycles}
    if engaged:
        m = run_metrics(data)
        assert Mode.ACTIVE in modes
        assert m["max_abs_e_y_m"] <= 0.04
        assert m["max_abs_command_rate_degps"] <= 15.0 + 1e-9
    else:
        assert Mode.ACTIVE not in modes
        assert FaultReason.SPEED_OUT_OF_RANGE in {c.reason for c in data.cycles}


class _OffsetLaw(LookaheadSteering):
    """The law with the EPS's angle 0.01 rad beside the road wheel's, as if fitted."""

    wheel_offset_rad = 0.01


def test_an_eps_angle_beside_the_wheel_s_moves_every_command_by_the_offset() -> None:
    """The same car seen through an EPS whose angles (measured and commanded) are b beside
    the wheel's: the same state after the dead time, every command and plan b further."""
    vehicle, actuator = VehicleParams(), ActuatorModel(dead_time_s=0.05, time_constant_s=0.08)
    config = LookaheadConfig(horizon=10, tyre=TyreSaturationConfig(enabled=False))
    plain, offset = LookaheadSteering(vehicle, actuator, config), _OffsetLaw(vehicle, actuator,
                                                                             config)
    b = offset.wheel_offset_rad
    x = np.linspace(0.0, 400.0, 801)
    path = ReferencePath.from_points(x, 0.002 * x**2 / 2.0)
    for k, command in enumerate(_commands(15)):
        plain.sent(0.02 * k, command)
        offset.sent(0.02 * k, command + b)
    z = np.array([0.1, 0.02, 0.01, 0.0])
    a = plain.step(0.3, z, 0.1, 0.012, 0.295, 20.0, path, 100.0, 0.015)
    c = offset.step(0.3, z, 0.1, 0.012 + b, 0.295, 20.0, path, 100.0, 0.015 + b)
    assert np.allclose(c.state_after_dead_time, a.state_after_dead_time, atol=1e-12)
    assert c.result.delta_feedback_rad == pytest.approx(a.result.delta_feedback_rad + b,
                                                        abs=1e-9)
    assert np.allclose(c.result.nominal_inputs, a.result.nominal_inputs + b, atol=1e-9)
    # and the filter's input is the wheel's
    assert offset.model_wheel_angle(20.0, 0.012 + b) == pytest.approx(
        plain.model_wheel_angle(20.0, 0.012), abs=1e-15)


@pytest.mark.parametrize("offset_rad", [0.01, -0.01])
def test_the_plan_keeps_the_eps_s_angle_limit_with_an_offset(offset_rad: float) -> None:
    """The angle limit is the EPS's: with the wheel b beside it, the model's bound is moved
    by b (the final limiter holds it anyway; the plan should not lean on that)."""
    mpc = LookaheadMpc(VehicleParams(), ActuatorModel(), LookaheadConfig())
    cfg = mpc.config
    for sign in (1.0, -1.0):
        mpc.reset()
        # the wheel near the limit already, and a curve of 4 m radius at 6 m/s: beyond it
        last = sign * (cfg.steering_angle_max_rad - 0.015)
        r = sign * 6.0 * np.full(cfg.horizon + 1, 0.25)
        z0 = np.array([0.0, 0.0, 0.0, 0.0, last])
        result = mpc.solve(z0, r, 0.0, last, 6.0, steering_offset_rad=offset_rad)
        commands = result.nominal_inputs + offset_rad  # the EPS's angles (gain 1)
        assert np.max(np.abs(commands)) <= cfg.steering_angle_max_rad + 1e-7
        assert np.max(np.abs(commands)) >= cfg.steering_angle_max_rad - 1e-3  # at the limit
        assert result.active.input_bound  # ControllerStatus says so, on either side


def test_a_road_wheel_beside_the_eps_s_straight_ahead_is_learnt_and_steered_out() -> None:
    """The emulator's EPS holding its angle with the road wheel 0.005 rad (0.3 deg) beside it
    (a bad alignment; the actuator's ``offset`` fault from the start), the 60 km/h lane change:
    0.045 m off the line when the law took the EPS's angle as the wheel's, within 0.03 m taking
    the understeer fit's offset b off it."""
    from dataclasses import replace

    from controller.node.params import profile_defaults
    from hil.harness import RunSpec, run_lockstep
    from hil.report import run_metrics
    from hil.scenario import load_scenario, with_values

    scenario = with_values(load_scenario("paper_60kph_mu04_nominal"), {
        "actuator.fault": "offset", "actuator.fault_at_s": 0.0,
        "actuator.fault_offset_rad": 0.005})
    corrected = profile_defaults("tubesteer")
    assert corrected.lookahead.understeer.corrects_offset
    understeer = replace(corrected.lookahead.understeer, corrects_offset=False)
    taken_as_is = replace(corrected, lookahead=replace(corrected.lookahead,
                                                       understeer=understeer))
    m = run_metrics(run_lockstep(scenario, RunSpec(), setup=corrected))
    assert m["max_abs_e_y_m"] <= 0.035
    assert m["max_abs_command_rate_degps"] <= 15.0 + 1e-9
    as_is = run_metrics(run_lockstep(scenario, RunSpec(), setup=taken_as_is))
    assert as_is["max_abs_e_y_m"] >= 1.4 * m["max_abs_e_y_m"]


def test_with_an_offset_the_law_keeps_the_eps_s_angle_limit_at_a_tight_curve() -> None:
    """The law near the limit, the EPS's angle b beside the wheel's: its commands and plan
    (the EPS's angles) stay within the limit and reach it."""
    vehicle, actuator = VehicleParams(), ActuatorModel()
    config = LookaheadConfig(tyre=TyreSaturationConfig(enabled=False))
    law = _OffsetLaw(vehicle, actuator, config)
    limit = config.steering_angle_max_rad
    # a circle of 4 m radius at 6 m/s: more than the wheel's 25 deg
    angle = np.linspace(0.0, math.pi, 400)
    path = ReferencePath.from_points(4.0 * np.sin(angle), 4.0 * (1.0 - np.cos(angle)))
    near = limit - 0.005
    for k in range(10):
        law.sent(0.02 * k, near)
    cycle = law.step(0.2, np.zeros(4), 0.0, near, 0.2, 6.0, path, 1.0, near)
    commands = np.concatenate(([cycle.result.delta_feedback_rad], cycle.result.nominal_inputs))
    assert np.max(commands) <= limit + 1e-7
    assert np.max(commands) >= limit - 1e-3
