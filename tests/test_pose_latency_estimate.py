"""The pose's latency learnt while the car drives (controller.law.pose_latency_estimate)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.law.pose_latency_estimate import (
    PoseLatencyEstimate,
    PoseLatencyEstimateConfig,
    latency_sigma,
    refined_minimum,
)

CONFIG = PoseLatencyEstimateConfig(enabled=True)


def _drive(estimate: PoseLatencyEstimate, latency_s: float, yaw_rate, seconds: float,
           seed: int = 2, start_s: float = 0.0) -> list[float]:
    """Feed a car whose yaw rate is ``yaw_rate(t)``: the gyro at 100 Hz (0.001 rad/s noise,
    0.002 rad/s off), poses at 50 Hz with 0.002 rad of noise, each ``latency_s`` late (the
    heading wrapped to [0, 2 pi), as the DBC has it); the latency in use after each pose."""
    rng = np.random.default_rng(seed)
    fine = np.arange(start_s - 1.0, start_s + seconds, 0.0005)
    heading = np.concatenate(([1.0], 1.0 + np.cumsum(yaw_rate(fine[:-1]) * 0.0005)))
    used = []
    for k in range(round(seconds / 0.01)):
        t = start_s + 0.01 * k
        estimate.on_yaw_rate(t, float(yaw_rate(np.array([t]))[0]) + 0.002
                             + 0.001 * rng.standard_normal())
        if k % 2 == 1:
            tp = t + 0.003
            psi = float(np.interp(tp - latency_s, fine, heading)) + 0.002 * rng.standard_normal()
            used.append(estimate.on_pose(tp, psi % math.tau))
    return used


def _weaving(t):
    return 0.15 * np.sin(2.0 * math.pi * 0.3 * t) + 0.05 * np.sin(2.0 * math.pi * 0.8 * t)


@pytest.mark.parametrize(("truth_s", "belief_s"), [(0.07, 0.0), (0.0, 0.1), (0.15, 0.15)])
def test_the_latency_in_use_moves_to_the_truth_and_stays(truth_s, belief_s):
    estimate = PoseLatencyEstimate(CONFIG, belief_s)
    used = _drive(estimate, truth_s, _weaving, 20.0)
    assert used[0] == belief_s
    assert used[-1] == pytest.approx(truth_s, abs=0.004)
    assert estimate.sigma_s <= CONFIG.max_sigma_s
    # each pose at most the step from the one before: the poses stay in order
    assert np.abs(np.diff(used)).max() <= CONFIG.max_step_s + 1e-12
    # once there, it stays (an estimate within its uncertainty is noise)
    settled = used[-200:]
    assert max(settled) - min(settled) <= 0.004


def test_a_straight_road_keeps_the_belief():
    estimate = PoseLatencyEstimate(CONFIG, 0.03)
    used = _drive(estimate, 0.09, lambda t: np.full_like(t, 0.0), 20.0)
    assert set(used) == {0.03}
    assert not estimate.sigma_s <= CONFIG.max_sigma_s


def test_frames_out_of_order_or_not_numbers_change_nothing():
    estimate = PoseLatencyEstimate(CONFIG, 0.0)
    _drive(estimate, 0.05, _weaving, 3.0)
    before = (estimate.latency_s, estimate.sigma_s, estimate.estimate_s)
    for t, v in ((math.nan, 0.1), (10.0, math.inf), (0.5, 0.1)):
        estimate.on_yaw_rate(t, v)
        assert estimate.on_pose(t, v) == before[0]
    assert (estimate.latency_s, estimate.sigma_s) == before[:2]


def test_after_a_reset_it_learns_on_from_what_it_had():
    estimate = PoseLatencyEstimate(CONFIG, 0.0)
    _drive(estimate, 0.06, _weaving, 15.0)
    estimate.reset()  # the clock stepped back: the frames go, what was learnt stays
    used = _drive(estimate, 0.06, _weaving, 2.0, seed=5, start_s=100.0)
    assert used[0] == pytest.approx(0.06, abs=0.004)


@pytest.mark.parametrize("belief", [-0.001, CONFIG.max_latency_s + 0.001])
def test_a_belief_beyond_the_candidates_is_refused(belief):
    with pytest.raises(ValueError, match="believed pose latency"):
        PoseLatencyEstimate(CONFIG, belief)


@pytest.mark.parametrize(("field", "value"), [("max_step_s", 0.011), ("max_latency_s", 0.6),
                                              ("step_s", 0.0), ("min_windows", 1.5),
                                              ("enabled", 1)])
def test_a_bad_config_is_refused_by_name(field, value):
    with pytest.raises(ValueError, match=field):
        PoseLatencyEstimateConfig(**{field: value})


def test_the_minimum_and_its_uncertainty_of_a_parabola():
    grid = 0.002 * np.arange(50)
    cost = 3.0 + 2e4 * (grid - 0.0431) ** 2
    best = int(np.argmin(cost))
    assert refined_minimum(grid, cost, best) == pytest.approx(0.0431, abs=1e-9)
    # the cost grows by 1 (the variance) 1/sqrt(2e4) from the minimum, either way
    assert latency_sigma(grid, cost, best, 1.0) == pytest.approx(1 / math.sqrt(2e4), rel=0.05)
    assert latency_sigma(grid, np.full(50, 3.0), 10, 1.0) == math.inf
    assert refined_minimum(grid, cost, 0) == 0.0


def test_a_window_beyond_5_s_is_refused():
    """(the frames of a window are kept: a bound on the memory)"""
    with pytest.raises(ValueError, match="window_s"):
        PoseLatencyEstimateConfig(window_s=5.001)
    assert PoseLatencyEstimateConfig(window_s=5.0).window_s == 5.0
