"""A path whose points scatter about the road (a recorded track): the scatter read from the
points, the curvature fit widened to average it out, crowded points thinned, and the pose's
noise that it adds to."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.law.path import CURVATURE_HALF_WINDOW_M, ReferencePath
from controller.law.path_scatter import (
    MAX_CURVATURE_NOISE_1PM,
    MIN_SPACING_PER_SCATTER,
    ROUNDING_SCATTER_M,
    fit_half_window_m,
    point_scatter_m,
    reference_noise,
    thinned,
)

_DS = 0.01
_LENGTH = 400.0


def road_s() -> np.ndarray:
    return np.arange(0.0, _LENGTH, _DS)


def road_kappa() -> np.ndarray:
    return np.interp(road_s(), [0, 50, 150, 250, 350, _LENGTH], [0, 0, 0.01, 0.01, 0, 0])


def road(spacing: float):
    """A clothoid into a 100 m circle and out again, at ``spacing`` [m]: x, y and the true
    curvature at each point, and the length of the polyline through them [m]."""
    kappa = road_kappa()
    psi = np.concatenate(([0.0], np.cumsum(kappa[:-1]) * _DS))
    x = np.concatenate(([0.0], np.cumsum(np.cos(psi[:-1])) * _DS))
    y = np.concatenate(([0.0], np.cumsum(np.sin(psi[:-1])) * _DS))
    keep = np.arange(0, kappa.size, round(spacing / _DS))
    x, y = x[keep], y[keep]
    return x, y, kappa[keep], float(np.sum(np.hypot(np.diff(x), np.diff(y))))


def scattered(spacing: float, scatter: float, seed: int = 3):
    x, y, kappa, _ = road(spacing)
    rng = np.random.default_rng(seed)
    return x + rng.normal(0.0, scatter, x.size), y + rng.normal(0.0, scatter, x.size), kappa


@pytest.mark.parametrize("spacing", [0.1, 0.5, 2.0])
@pytest.mark.parametrize("scatter", [0.005, 0.02])
def test_the_scatter_is_read_from_the_points(spacing, scatter):
    x, y, _ = scattered(spacing, scatter)
    assert point_scatter_m(x, y) == pytest.approx(scatter, rel=0.2)


def test_points_on_a_curve_scatter_by_their_rounding_only():
    x, y, _, _ = road(0.5)
    # a clothoid's own curvature change leaves a few micrometres: kappa' ds^3 / 2
    assert point_scatter_m(x, y) < 1e-5
    # the 4 decimals of a path file: a scatter of 0.1 mm / sqrt(12)
    assert point_scatter_m(np.round(x, 4), np.round(y, 4)) < 1e-4


def test_a_corner_does_not_read_as_scatter():
    # a polyline of two straights at right angles, 0.5 m apart: one point bends at once
    s = np.arange(0.0, 50.0, 0.5)
    x = np.concatenate((s, np.full(s.size - 1, 50.0)))
    y = np.concatenate((np.zeros(s.size), s[1:]))
    assert point_scatter_m(x, y) == 0.0


@pytest.mark.parametrize("spacing", [2.0, 5.0, 10.0])
def test_a_coarse_path_on_a_curve_keeps_its_points_and_its_fit(spacing):
    """Points 2-10 m apart on a 200 m sine wave of 1.75 m (a map's): the curve's own change
    between points is not scatter (the height's second difference cancels it)."""
    x = np.arange(0.0, 600.0 + 1e-9, spacing)
    y = 1.75 * np.sin(2.0 * np.pi * x / 200.0)
    auto = ReferencePath.from_points(x, y)
    fixed = ReferencePath.from_points(x, y, curvature_half_window_m=CURVATURE_HALF_WINDOW_M)
    assert auto.point_count == x.size
    assert auto.curvature_half_window_m < max(spacing, 3.5)
    np.testing.assert_allclose(auto.curvature_1pm, fixed.curvature_1pm, atol=1e-12)


def test_too_few_points_read_no_scatter():
    x = np.array([0.0, 5.0, 10.0, 15.0, 20.0])
    assert point_scatter_m(x, np.array([0.0, 0.01, 0.0, 0.03, 0.0])) == 0.0


def test_a_path_on_a_curve_keeps_the_fixed_window_and_its_curvature():
    x, y, _, _ = road(0.5)
    auto = ReferencePath.from_points(x, y)
    fixed = ReferencePath.from_points(x, y, curvature_half_window_m=CURVATURE_HALF_WINDOW_M)
    assert auto.curvature_half_window_m == CURVATURE_HALF_WINDOW_M
    np.testing.assert_array_equal(auto.curvature_1pm, fixed.curvature_1pm)
    np.testing.assert_array_equal(auto.heading_rad, fixed.heading_rad)


@pytest.mark.parametrize(("spacing", "scatter"), [(0.5, 0.01), (0.5, 0.03), (2.0, 0.03),
                                                  (0.1, 0.02), (0.02, 0.02)])
def test_the_widened_fit_keeps_the_curvature_noise_near_its_target(spacing, scatter):
    """1 cm at 0.5 m is a good RTK track at 90 km/h; 2 cm at 0.1 m and 0.02 m, tracks
    recorded at 50 Hz while creeping (their points thinned to 30 scatters apart). The
    curvature's mean and the length are the road's (crowded points would stretch both)."""
    x, y, kappa = scattered(spacing, scatter)
    auto = ReferencePath.from_points(x, y)
    fixed = ReferencePath.from_points(x, y, curvature_half_window_m=CURVATURE_HALF_WINDOW_M)
    true_length = road(spacing)[3]
    assert auto.length_m == pytest.approx(true_length, rel=2e-3)
    truth = np.interp(auto.s_m * true_length / auto.length_m, road_s(), road_kappa())
    inner = (auto.s_m > 30.0) & (auto.s_m < auto.length_m - 30.0)
    err_auto = (auto.curvature_1pm - truth)[inner]
    err_fixed = np.sqrt(np.mean((fixed.curvature_1pm - kappa)[30:-30] ** 2))
    assert auto.curvature_half_window_m > CURVATURE_HALF_WINDOW_M
    assert np.sqrt(np.mean(err_auto**2)) < 2.0 * MAX_CURVATURE_NOISE_1PM
    assert abs(np.mean(err_auto)) < 0.1 * MAX_CURVATURE_NOISE_1PM
    assert np.sqrt(np.mean(err_auto**2)) < err_fixed / 8.0


def test_crowded_points_are_thinned_to_their_scatter():
    x, y, _ = scattered(0.05, 0.02)
    keep = thinned(x, y, 0.02)
    gaps = np.hypot(np.diff(x[keep]), np.diff(y[keep]))
    assert keep[0] == 0 and keep[-1] == x.size - 1
    assert np.all(gaps[:-1] >= MIN_SPACING_PER_SCATTER * 0.02)
    assert keep.size < x.size / 5
    # a path whose points lie far enough apart, or whose scatter is rounding, keeps them all
    assert thinned(x[::20], y[::20], 0.02).size == x[::20].size
    assert thinned(x, y, 0.5 * ROUNDING_SCATTER_M).size == x.size


def test_a_stop_in_a_recorded_track_collapses_to_a_point():
    """1 s standing at 50 Hz with 1 cm of jitter, in a straight track at 0.5 m: without the
    thinning the jitter's segments made the heading turn by radians at the stop."""
    x = np.arange(0.0, 200.0, 0.5)
    i = np.searchsorted(x, 100.0)
    xs = np.concatenate((x[:i], np.full(50, 100.0), x[i:]))
    rng = np.random.default_rng(2)
    xn, yn = xs + rng.normal(0.0, 0.01, xs.size), rng.normal(0.0, 0.01, xs.size)
    path = ReferencePath.from_points(xn, yn)
    assert path.length_m == pytest.approx(200.0, abs=1.0)
    assert np.abs(path.heading_rad).max() < 0.01
    assert np.abs(path.curvature_1pm).max() < 0.005


def test_the_window_is_the_least_that_keeps_the_noise_and_within_its_bounds():
    assert fit_half_window_m(0.0, 2.0) == 2.0
    w = fit_half_window_m(0.01, 2.0)
    assert (3.0 / math.sqrt(2.0)) * 0.01 / w**2 == pytest.approx(MAX_CURVATURE_NOISE_1PM)
    assert fit_half_window_m(10.0, 2.0) == 25.0


def test_the_reference_noise_is_none_below_rounding_and_spans_a_segment_at_least():
    assert reference_noise(0.5 * ROUNDING_SCATTER_M, 2.0, 0.5) == (0.0, 0.0)
    lateral, heading = reference_noise(0.01, 6.0, 0.5)
    assert lateral == 0.01 and heading == pytest.approx(0.01 / (math.sqrt(2.0) * 6.0))
    # a fit over the adjacent segments only (a window of 0): their length is the span
    assert reference_noise(0.01, 0.0, 2.0)[1] == pytest.approx(0.01 / (math.sqrt(2.0) * 2.0))


def test_the_fitted_headings_scatter_as_heading_noise_says():
    x, y, _, _ = road(0.5)
    rng = np.random.default_rng(11)
    errors = []
    for _ in range(20):
        xn, yn = x + rng.normal(0.0, 0.01, x.size), y + rng.normal(0.0, 0.01, x.size)
        clean = ReferencePath.from_points(x, y, curvature_half_window_m=6.0)
        noisy = ReferencePath.from_points(xn, yn, curvature_half_window_m=6.0)
        errors.append((noisy.heading_rad - clean.heading_rad)[40:-40])
    assert np.std(np.concatenate(errors)) == pytest.approx(reference_noise(0.01, 6.0, 0.5)[1],
                                                           rel=0.2)


def test_the_node_adds_the_paths_scatter_to_the_poses_noise():
    """The lateral and heading errors are measured against the path: a recorded track's own
    scatter adds to the pose's (PoseStdDevXY, PoseStdDevHeading) in the filter."""
    from node_script import ScriptedSender, car_on_path

    from controller.node.core import ControllerCore
    from controller.node.params import profile_defaults
    from dbc.codec import load_database

    db = load_database()
    x, y, _ = scattered(0.5, 0.02)
    path = ReferencePath.from_points(x, y)
    clean = ReferencePath.from_points(*road(0.5)[:2])
    stds = {}
    for name, p in (("scattered", path), ("clean", clean)):
        core = ControllerCore(p, profile_defaults("tubesteer"), db)
        seen = []
        fuse = core.estimator.update_pose

        def spy(*args, _fuse=fuse, _seen=seen, **kwargs):
            _seen.append((kwargs["e_y_std_m"], kwargs["e_psi_std_rad"]))
            return _fuse(*args, **kwargs)

        core.estimator.update_pose = spy
        car = car_on_path(clean, 100.0, 20.0)
        for frame in ScriptedSender(db).cycle(0.0, car):
            core.on_frame(frame, frame.timestamp)
        stds[name] = seen[-1]
    # ScriptedSender's pose: 0.03 m, 0.003 rad
    assert stds["clean"] == (0.03, 0.003)
    extra = reference_noise(path.point_scatter_m, path.curvature_half_window_m, 0.5)
    assert stds["scattered"][0] == pytest.approx(math.hypot(0.03, extra[0]))
    assert stds["scattered"][1] == pytest.approx(math.hypot(0.003, extra[1]))
    assert stds["scattered"][0] > 0.035


def test_a_car_tracks_a_track_recorded_with_centimetres_of_scatter():
    """The winding road of tools.recorded_path_study at 90 km/h, recorded every 0.5 m with
    1 cm of scatter: with the fit at the fixed 2 m the robust controller steered at the rate
    limit in a third of the frames and ran 0.18 m off (docs/method.md)."""
    from tools.recorded_path_study import drive

    row = drive(90.0, 0.5, 0.01, "chosen")
    assert row["half_window_m"] > 5.0
    assert row["max_abs_e_y_m"] < 0.07
    assert row["rate_limited_fraction"] < 0.02
