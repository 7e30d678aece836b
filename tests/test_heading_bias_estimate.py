"""The pose heading's bias learnt while the car drives (controller.law.heading_bias_estimate),
and what the node does with it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.law.estimator_model import disturbance_steady_state
from controller.law.heading_bias_estimate import (
    CHANGE_SIGMAS,
    HeadingBiasEstimate,
    HeadingBiasEstimateConfig,
)
from controller.law.model import (
    VehicleParams,
    error_model,
    steady_sideslip_rad,
    steady_state_closed_form,
)
from controller.law.path import Projection
from controller.node.heading_bias import HeadingBias

CONFIG = HeadingBiasEstimateConfig(enabled=True)
CAR = VehicleParams()
SPEED = 20.0


def _drive(estimate: HeadingBiasEstimate, bias_rad: float, seconds: float, *,
           weave_rad: float = 0.01, side_acceleration_mps2: float = 0.0,
           sideslip_known: bool = True, seed: int = 3, start_s: float = 0.0,
           jump_at_s: float = math.inf, jump_m: float = 0.0,
           heading_offset_rad: float = 0.0) -> list[float]:
    """A car at 20 m/s weaving gently about a straight path (its heading error
    ``weave_rad`` sin(2 pi t / 8 s)), pushed sideways by a constant force per mass
    ``side_acceleration_mps2`` (a bank's: it crabs), moving at its heading plus the model's
    sideslip; poses at 50 Hz with 3 cm and 0.003 rad of noise, the heading ``bias_rad`` off,
    from ``start_s`` on. ``sideslip_known`` False hands the estimate a sideslip of 0; from
    ``jump_at_s`` the poses lie ``jump_m`` to the left; ``heading_offset_rad`` is added to the
    car's heading error (pi: it drives the other way). The bias in use after each pose."""
    rng = np.random.default_rng(seed)
    dt = 0.02
    e_y, used = 0.0, []
    for k in range(round(seconds / dt)):
        t = start_s + k * dt
        e_psi = weave_rad * math.sin(2 * math.pi * t / 8.0)
        r = weave_rad * 2 * math.pi / 8.0 * math.cos(2 * math.pi * t / 8.0)
        a = SPEED * r + side_acceleration_mps2
        beta = steady_sideslip_rad(CAR, SPEED, r, a)
        e_y += SPEED * (e_psi + beta) * dt
        jump = jump_m if t >= jump_at_s else 0.0
        heading = math.remainder(e_psi + heading_offset_rad + bias_rad
                                 + 0.003 * rng.standard_normal(), math.tau)
        used.append(estimate.on_pose(t, e_y + jump + 0.03 * rng.standard_normal(), heading,
                                     SPEED, beta if sideslip_known else 0.0, a))
    return used


def test_the_sideslip_is_the_steady_state_s_heading_error_with_the_sign_turned():
    kappa = 1 / 150.0
    ss = steady_state_closed_form(CAR, SPEED, kappa)
    beta = steady_sideslip_rad(CAR, SPEED, SPEED * kappa, SPEED**2 * kappa)
    assert beta == pytest.approx(-ss.heading_error_rad, rel=1e-12)
    # on a straight, pushed sideways (a bank): the error model's steady state with the side
    # force, the accelerometer reading its tyres' share
    model = error_model(CAR, SPEED)
    for side in (-0.78, 0.5):
        ss = disturbance_steady_state(model, 0.0, side)
        x = np.array([0.0, 0.0, ss.heading_error_rad, 0.0])
        tyres = float(model.A[1] @ x + model.B1[1] * ss.steering_rad)
        assert steady_sideslip_rad(CAR, SPEED, 0.0, tyres) == pytest.approx(
            -ss.heading_error_rad, rel=1e-9)


@pytest.mark.parametrize("bias", [0.01, -0.02])
def test_a_biased_heading_is_learnt_from_the_track_and_taken_off_gradually(bias):
    estimate = HeadingBiasEstimate(CONFIG)
    used = _drive(estimate, bias, 20.0)
    assert estimate.estimate_rad == pytest.approx(bias, abs=3e-4)
    assert used[-1] == pytest.approx(bias, abs=3e-4)
    assert np.max(np.abs(np.diff([0.0, *used]))) <= CONFIG.max_step_rad + 1e-15
    # certain after five stretches of a second, then as fast as the step allows
    assert used[round(4.0 / 0.02)] == 0.0
    assert abs(used[round(8.0 / 0.02)] - bias) < 0.05 * abs(bias)


def test_an_unbiased_heading_is_left_as_it_is():
    estimate = HeadingBiasEstimate(CONFIG)
    used = _drive(estimate, 0.0, 60.0)
    assert abs(estimate.estimate_rad) < CHANGE_SIGMAS * estimate.sigma_rad
    assert set(used) == {0.0}


def test_a_car_crabbing_on_a_bank_is_not_taken_for_a_bias():
    # a bank of 0.08: the tyres hold 0.78 m/s^2, and the car moves 0.0018 rad beside its heading
    estimate = HeadingBiasEstimate(CONFIG)
    used = _drive(estimate, 0.0, 30.0, side_acceleration_mps2=0.78)
    assert set(used) == {0.0}
    # without the sideslip the crab would read as a bias of that size
    blind = HeadingBiasEstimate(CONFIG)
    _drive(blind, 0.0, 30.0, side_acceleration_mps2=0.78, sideslip_known=False)
    assert blind.estimate_rad == pytest.approx(
        -steady_sideslip_rad(CAR, SPEED, 0.0, 0.78), rel=0.15)


def test_readings_beyond_the_linear_tyres_or_too_slow_are_not_taken():
    cfg = CONFIG
    estimate = HeadingBiasEstimate(cfg)
    # the weave's own V r is up to 0.16 m/s^2
    _drive(estimate, 0.01, 20.0, side_acceleration_mps2=cfg.max_lateral_acceleration_mps2 + 0.2)
    assert estimate.bias_rad == 0.0 and math.isnan(estimate.estimate_rad)
    slow = HeadingBiasEstimate(HeadingBiasEstimateConfig(enabled=True, min_speed_mps=25.0))
    _drive(slow, 0.01, 20.0)
    assert slow.bias_rad == 0.0


def test_the_bias_in_use_stays_within_its_bound():
    cfg = HeadingBiasEstimateConfig(enabled=True, max_bias_rad=0.005, max_step_rad=0.001)
    estimate = HeadingBiasEstimate(cfg)
    used = _drive(estimate, 0.01, 20.0)
    assert max(used) == pytest.approx(0.005, abs=1e-12)
    assert estimate.estimate_rad == pytest.approx(0.01, abs=3e-4)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_reading_ends_the_stretch_is_not_taken_and_learning_goes_on(bad):
    estimate = HeadingBiasEstimate(CONFIG)
    _drive(estimate, 0.01, 10.0)
    before = (estimate.bias_rad, estimate.estimate_rad)
    for args in [(bad, 0.0, 0.0, 20.0, 0.0, 0.0), (10.01, bad, 0.0, 20.0, 0.0, 0.0),
                 (10.01, 0.0, bad, 20.0, 0.0, 0.0), (10.01, 0.0, 0.0, bad, 0.0, 0.0),
                 (10.01, 0.0, 0.0, 20.0, bad, 0.0), (10.01, 0.0, 0.0, 20.0, 0.0, bad)]:
        assert estimate.on_pose(*args) == before[0]
    assert (estimate.bias_rad, estimate.estimate_rad) == before
    # the sums are as they were (not poisoned): the fit goes on, surer
    sigma = estimate.sigma_rad
    _drive(estimate, 0.01, 20.0, start_s=10.02, seed=4)
    assert estimate.estimate_rad == pytest.approx(0.01, abs=3e-4)
    assert estimate.sigma_rad < 0.8 * sigma


def test_a_reading_back_in_time_is_not_taken():
    estimate = HeadingBiasEstimate(CONFIG)
    used = _drive(estimate, 0.01, 10.0)
    # inside an open stretch, with a heading far off: it would move the fit if it were taken
    assert estimate.on_pose(9.5, 0.0, 0.15, SPEED, 0.0, 0.0) == used[-1]
    assert estimate.estimate_rad == pytest.approx(0.01, abs=3e-4)


def test_a_pose_that_jumps_is_not_read_as_a_bias():
    # a relocalisation 0.5 m to the side 3 s into the drive (RTK gaining its fix)
    estimate = HeadingBiasEstimate(CONFIG)
    used = _drive(estimate, 0.0, 30.0, jump_at_s=3.0, jump_m=0.5)
    assert max(map(abs, used)) == 0.0


def test_a_car_driving_the_other_way_or_across_is_not_read_as_a_bias():
    estimate = HeadingBiasEstimate(CONFIG)
    used = _drive(estimate, 0.0, 20.0, heading_offset_rad=math.pi)
    assert set(used) == {0.0} and math.isnan(estimate.estimate_rad)
    across = HeadingBiasEstimate(CONFIG)
    used = _drive(across, 0.0, 20.0, heading_offset_rad=CONFIG.max_heading_error_rad + 0.01)
    assert set(used) == {0.0}


@pytest.mark.parametrize("field, value", [
    ("enabled", 1), ("min_speed_mps", 0.0), ("max_lateral_acceleration_mps2", -1.0),
    ("forget_s", math.inf), ("max_sigma_rad", math.nan), ("max_bias_rad", 0.3),
    ("max_step_rad", True), ("min_readings", 5), ("min_readings", 50.0),
    ("min_stretches", 2), ("max_heading_error_rad", 0.25), ("max_lateral_error_m", 0.0)])
def test_a_bad_config_is_refused_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"HeadingBiasEstimateConfig.{field}"):
        HeadingBiasEstimateConfig(**{field: value})


def test_the_node_learns_a_biased_heading_before_it_engages_and_tracks_as_if_it_had_none():
    # the paper's 60 km/h lane change, the heading 0.01 rad off (7 cm of steady offset when
    # taken as it comes, docs/method.md), the driver driving the first 6 s
    from hil.harness import RunSpec, run_lockstep
    from hil.report import run_metrics
    from hil.scenario import load_scenario, with_values

    scenario = with_values(load_scenario("paper_60kph_mu04_nominal"), {
        "sensors.heading_bias_rad": 0.01, "driver.engage_at_s": 6.0, "path.lead_in_m": 150.0,
        "duration_s": 13.0})
    data = run_lockstep(scenario, RunSpec())
    biases = [c.heading_bias_rad for c in data.cycles]
    assert biases[-1] == pytest.approx(0.01, abs=5e-4)
    assert run_metrics(data)["max_abs_e_y_m"] < 0.03


def test_the_node_takes_no_pose_beyond_the_path_s_ends():
    # beyond an end the projection's lateral error is the distance to the end point: a car
    # driving on past it would read as one crossing the path at a steep angle
    bias = HeadingBias(CONFIG)

    def projection(t: float, off_end: bool) -> Projection:
        return Projection(0, 20.0 * t, 20.0 * t, 0.0, 0.0, 0.0, 0.5 * t if off_end else 0.0,
                          None, off_end, False)

    for k in range(500):
        t = 0.02 * k
        bias.on_pose(t, projection(t, off_end=True), 0.01, SPEED, 0.0, CAR)
    assert bias.bias_rad == 0.0 and math.isnan(bias.estimate.estimate_rad)
    for k in range(500, 1500):
        t = 0.02 * k
        bias.on_pose(t, projection(t, off_end=False), 0.01, SPEED, 0.0, CAR)
    assert bias.bias_rad == pytest.approx(0.01, abs=1e-4)
