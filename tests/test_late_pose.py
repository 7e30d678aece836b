"""A pose that is old when it arrives (controller.law.late_pose): the estimate the same as a
filter that had every measurement at the time it was taken, and what that is worth on the road."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from controller.law.estimator import ErrorStateEstimator
from controller.law.estimator_counters import Verdict
from controller.law.estimator_params import MAX_POSE_LATENCY_S, EstimatorParams
from controller.law.late_pose import LatePoseEstimator
from controller.law.path import ReferencePath
from controller.law.preview import PreviewParams
from controller.node.params import TUBESTEER_ESTIMATOR
from controller.node.pose_input import PoseInput

LATENCY_S = 0.045  # not a whole number of frame times: no pose is taken with another frame
PARAMS = replace(TUBESTEER_ESTIMATOR, pose_latency_s=LATENCY_S)
SPEED_MPS = 20.0


def _drive(duration_s: float, seed: int = 3,
           between: bool = False) -> list[tuple[float, int, str, tuple, dict]]:
    """The node's calls of a car weaving on a curve, as (arrival time, order, method, args,
    kwargs): VehicleDynamics at 100 Hz (yaw rate, lateral acceleration), a prediction at each
    pose's position frame and each cycle, the pose at 50 Hz (at its position frame's time);
    ``between``: a yaw rate comes between the pose's two frames."""
    rng = np.random.default_rng(seed)
    calls = []
    for k in range(round(duration_s / 0.01)):
        t = 0.003 + 0.01 * k
        kappa = 0.004 + 0.002 * math.sin(t)
        r = SPEED_MPS * kappa + 0.05 * math.sin(3.0 * t) + 0.001 * rng.standard_normal()
        a_y = SPEED_MPS * r + 0.05 * rng.standard_normal()
        steer = 0.02 + 0.01 * math.sin(3.0 * t)
        calls.append((t, 0, "update_yaw_rate", (r, SPEED_MPS, kappa), {}))
        calls.append((t, 1, "update_lateral_acceleration", (a_y, SPEED_MPS, kappa, steer), {}))
        if k % 2 == 0:
            tp = t + 0.004
            e_y = 0.1 * math.sin(2.0 * tp) + 0.02 * rng.standard_normal()
            e_psi = 0.01 * math.cos(2.0 * tp) + 0.002 * rng.standard_normal()
            calls.append((tp, 0, "predict_to", (SPEED_MPS, kappa, steer), {}))
            calls.append((tp, 0, "expect_pose", (), {}))
            if between:
                calls.append((tp + 0.0015, 0, "update_yaw_rate", (r, SPEED_MPS, kappa), {}))
            calls.append((tp, 1, "update_pose", (e_y, e_psi), {"e_y_std_m": 0.02}))
            calls.append((tp + 0.002, 0, "predict_to", (SPEED_MPS, kappa, steer), {}))
    return calls


def _in_order(calls) -> ErrorStateEstimator:
    """A filter that had every call at the time it was taken (a pose LATENCY_S before it
    arrived)."""
    taken = sorted(((t - LATENCY_S if name == "update_pose" else t), i, name, args, kw)
                   for i, (t, _, name, args, kw) in enumerate(calls) if name != "expect_pose")
    f = ErrorStateEstimator(params=PARAMS)
    for t, _, name, args, kw in taken:
        getattr(f, name)(t, *args, **kw)
    return f


@pytest.mark.parametrize("between", [False, True])
def test_a_late_pose_gives_the_estimate_of_every_measurement_fused_when_it_was_taken(between):
    """Also with a yaw rate between a pose's two frames (a VehicleDynamics frame may win the
    bus between them): the pose's time is its first frame's, and what came after waits."""
    calls = _drive(0.8, between=between)
    late = LatePoseEstimator(params=PARAMS)
    compared = 0
    for n, (t, _, name, args, kw) in enumerate(calls):
        getattr(late, name)(t, *args, **kw)
        if name == "update_pose" and late.initialised:
            x, P = late.estimate()
            x_ref, P_ref = _in_order(calls[:n + 1]).estimate()
            np.testing.assert_array_equal(x, x_ref)
            np.testing.assert_array_equal(P, P_ref)
            compared += 1
    assert compared >= 35
    assert late.snapshot().pose.too_old == 0
    # and it is not the filter that fuses the pose when it arrives
    plain = ErrorStateEstimator(params=PARAMS)
    for t, _, name, args, kw in calls:
        if name != "expect_pose":
            getattr(plain, name)(t, *args, **kw)
    assert not np.allclose(plain.state(), late.state(), rtol=0.0, atol=1e-6)


def test_each_measurement_is_counted_once():
    calls = _drive(0.6)
    late = LatePoseEstimator(params=PARAMS)
    for t, _, name, args, kw in calls:
        getattr(late, name)(t, *args, **kw)
    snap = late.snapshot()
    poses = sum(name == "update_pose" for _, _, name, _, _ in calls)
    yaw_rates = sum(name == "update_yaw_rate" for _, _, name, _, _ in calls)
    assert snap.pose.accepted + snap.pose.gated + snap.pose.not_ready == poses
    assert snap.yaw_rate.accepted + snap.yaw_rate.gated + snap.yaw_rate.not_ready == yaw_rates


def test_a_pose_taken_before_a_measurement_older_than_the_latency_is_refused_as_too_old():
    """A measurement older than the latency comes before every pose still to arrive: the
    filter of the poses' time has it at once, and a pose taken before it is a reordered one."""
    late = LatePoseEstimator(params=PARAMS)
    calls = _drive(0.4)
    for t, _, name, args, kw in calls:
        getattr(late, name)(t, *args, **kw)
    # the poses stop; the car's own sensors go on
    yaw_rate = next(args for _, _, name, args, _ in reversed(calls) if name == "update_yaw_rate")
    t = calls[-1][0]
    while t < calls[-1][0] + 0.3:
        t += 0.01
        assert late.update_yaw_rate(t, *yaw_rate) is Verdict.ACCEPTED
    assert late.update_pose(t - 0.06 + LATENCY_S, 0.0, 0.0) is Verdict.TOO_OLD
    assert late.update_pose(t + 0.001, 0.0, 0.0) is Verdict.ACCEPTED
    assert late.finite


@pytest.mark.parametrize("step_s", [0.0, 0.002])
def test_the_latency_may_grow_by_its_step_a_pose(step_s):
    late = LatePoseEstimator(params=PARAMS, latency_step_s=step_s)
    late.set_pose_latency(LATENCY_S + 0.05)
    assert late.pose_latency_s == pytest.approx(LATENCY_S + step_s)
    late.set_pose_latency(0.01)
    assert late.pose_latency_s == 0.01
    late.set_pose_latency(math.nan)
    assert late.pose_latency_s == 0.01
    late.set_pose_latency(-1.0)
    assert late.pose_latency_s == 0.0


def test_reset_drops_the_estimate_and_keeps_the_counts():
    late = LatePoseEstimator(params=PARAMS)
    for t, _, name, args, kw in _drive(0.3):
        getattr(late, name)(t, *args, **kw)
    yaw_rate = late.update_yaw_rate(late.time_s + 0.001, 0.08, SPEED_MPS, 0.004)
    before = late.snapshot().yaw_rate
    late.reset()
    after = late.snapshot().yaw_rate
    assert yaw_rate is not Verdict.INVALID
    assert (after.accepted, after.gated) == (before.accepted, before.gated)
    assert not late.initialised
    assert late.update_pose(1.0, 0.1, 0.0) is Verdict.ACCEPTED  # initialises again
    assert late.initialised and late.time_s == pytest.approx(1.0 - LATENCY_S, abs=1e-4)


def test_a_time_that_is_not_a_number_is_refused_and_holds_nothing_up():
    late = LatePoseEstimator(params=PARAMS)
    calls = _drive(0.6)
    for n, (t, _, name, args, kw) in enumerate(calls):
        getattr(late, name)(t, *args, **kw)
        if n == 40:
            assert late.update_yaw_rate(math.nan, 0.08, SPEED_MPS, 0.004) is Verdict.INVALID
    np.testing.assert_array_equal(late.state(), _in_order(calls).state())
    assert late.snapshot().yaw_rate.invalid == 1


def test_a_copy_of_the_filter_is_a_filter_of_its_own():
    f = ErrorStateEstimator(params=PARAMS)
    for t, _, name, args, kw in _drive(0.3):
        if name != "expect_pose":
            getattr(f, name)(t, *args, **kw)
    g = f.copy()
    x, P = f.estimate()
    before = f.snapshot()
    g.update_pose(g.time_s + 0.01, 0.5, 0.05)
    g.predict_to(g.time_s + 0.05, SPEED_MPS, 0.0, 0.0)
    np.testing.assert_array_equal(f.estimate()[0], x)
    np.testing.assert_array_equal(f.estimate()[1], P)
    assert f.snapshot().pose == before.pose and f.time_s == before.time_s
    # and the same calls on both give the same estimate
    h = f.copy()
    for e in (f, h):
        e.update_yaw_rate(e.time_s + 0.01, 0.1, SPEED_MPS, 0.004)
    np.testing.assert_array_equal(f.state(), h.state())


@pytest.mark.parametrize("latency", [0.0, MAX_POSE_LATENCY_S])
def test_a_pose_latency_within_the_range_is_taken(latency):
    assert EstimatorParams(pose_latency_s=latency).pose_latency_s == latency


@pytest.mark.parametrize("latency", [-1e-9, MAX_POSE_LATENCY_S + 1e-9, math.nan, True])
def test_a_pose_latency_beyond_the_range_is_refused_by_name(latency):
    with pytest.raises(ValueError, match="pose_latency_s"):
        EstimatorParams(pose_latency_s=latency)


def test_the_car_is_placed_ahead_of_the_pose_by_the_distance_it_covered():
    s = np.linspace(0.0, 100.0, 201)
    kappa = np.where(s < 50.0, 0.0, 0.01)
    heading = np.concatenate(([0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * np.diff(s))))
    x = np.concatenate(([0.0], np.cumsum(np.cos(heading[:-1]) * np.diff(s))))
    y = np.concatenate(([0.0], np.cumsum(np.sin(heading[:-1]) * np.diff(s))))
    path = ReferencePath.from_points(x, y, curvature_half_window_m=2.0)
    pose = PoseInput(path, PreviewParams())
    at = pose.position(1, 45.0, 0.0, 0.0)
    assert at.arc_length_m == at.projection.s_m
    assert at.curvature_1pm == at.projection.curvature_1pm
    ahead = pose.position(2, 45.0, 0.0, 0.0, ahead_m=10.0)
    assert ahead.arc_length_m == pytest.approx(at.projection.s_m + 10.0)
    assert ahead.curvature_1pm == pytest.approx(0.01, rel=0.02) and at.curvature_1pm < 1e-3
    assert pose.heading(2, 0.0, 1) is ahead
    assert pose.arc_length_m == ahead.arc_length_m and pose.curvature_1pm == ahead.curvature_1pm
    assert pose.position(3, 45.0, 0.0, 0.0, ahead_m=1e3).arc_length_m == path.length_m


def test_a_pose_100_ms_late_believed_or_learnt_is_tracked_far_closer():
    """On the emulator: the 60 km/h lane change with the pose 100 ms late went 0.84 m wide
    when the node took the pose as it arrived; believing the latency, 0.03 m (0.015 m without
    latency); learning it during the lane change (the tubesteer default), 0.12 m, and the
    latency in use ends within 5 ms of the truth."""
    from controller.node.params import profile_defaults
    from hil.harness import RunSpec, run_lockstep
    from hil.report import run_metrics
    from hil.scenario import load_scenario, with_values

    scenario = with_values(load_scenario("paper_60kph_mu04_nominal"),
                           {"sensors.pose_latency_s": 0.1})
    learning = profile_defaults("tubesteer")
    assert learning.pose_latency.enabled
    believing = replace(learning, estimator=replace(learning.estimator, pose_latency_s=0.1))
    m = run_metrics(run_lockstep(scenario, RunSpec(), setup=believing))
    assert m["max_abs_e_y_m"] <= 0.05
    assert m["max_abs_command_rate_degps"] <= 15.0 + 1e-9
    unaware = replace(learning, pose_latency=replace(learning.pose_latency, enabled=False))
    alone = run_metrics(run_lockstep(scenario, RunSpec(), setup=unaware))
    assert alone["max_abs_e_y_m"] >= 5 * m["max_abs_e_y_m"]
    data = run_lockstep(scenario, RunSpec(), setup=learning)
    learnt = run_metrics(data)
    assert learnt["max_abs_e_y_m"] <= 0.5 * alone["max_abs_e_y_m"]
    assert data.cycles[0].pose_latency_s == 0.0
    assert data.cycles[-1].pose_latency_s == pytest.approx(0.1, abs=0.005)


def test_a_first_half_without_its_second_holds_the_calls_up_no_longer_than_the_lag():
    """A PosePosition whose PoseHeading never comes (lost, or the localisation stopped): the
    car's frames go into the pose-time filter again once it is max_measurement_lag_s old, and
    the next whole pose is fused as usual."""
    late = LatePoseEstimator(params=PARAMS)
    calls = _drive(0.4)
    for t, _, name, args, kw in calls:
        getattr(late, name)(t, *args, **kw)
    yaw_rate = next(args for _, _, name, args, _ in reversed(calls) if name == "update_yaw_rate")
    t = calls[-1][0] + 0.001
    late.expect_pose(t)  # and no heading
    for _ in range(100):
        t += 0.01
        late.update_yaw_rate(t, *yaw_rate)
    waiting = len(late._queue)  # the work the next pose would replay
    assert waiting <= (LATENCY_S + PARAMS.max_measurement_lag_s) / 0.01 + 2
    late.expect_pose(t + 0.001)
    assert late.update_pose(t + 0.001, 0.0, 0.0) is Verdict.ACCEPTED


def test_a_latency_that_grows_between_a_pose_s_two_halves_keeps_the_pose():
    late = LatePoseEstimator(params=PARAMS, latency_step_s=0.002)
    calls = _drive(0.6, between=True)
    for t, _, name, args, kw in calls:
        if name == "update_pose":
            late.set_pose_latency(late.pose_latency_s + 0.002)  # while the heading is on its way
        getattr(late, name)(t, *args, **kw)
    assert late.snapshot().pose.too_old == 0
