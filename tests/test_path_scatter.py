"""A path whose points scatter about the road (a recorded track): the scatter read from the
points, the curvature fit widened to average it out, and the pose's noise that it adds to."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.law.path import CURVATURE_HALF_WINDOW_M, ReferencePath
from controller.law.path_scatter import (
    MAX_CURVATURE_NOISE_1PM,
    chord_segments,
    fit_half_window_m,
    heading_noise_rad,
    point_scatter_m,
)


def road(spacing: float, length: float = 400.0):
    """A clothoid into a 100 m circle and out again, at ``spacing`` [m]: x, y and the true
    curvature at each point."""
    ds = 0.01
    s = np.arange(0.0, length, ds)
    kappa = np.interp(s, [0, 50, 150, 250, 350, length], [0, 0, 0.01, 0.01, 0, 0])
    psi = np.concatenate(([0.0], np.cumsum(kappa[:-1]) * ds))
    x = np.concatenate(([0.0], np.cumsum(np.cos(psi[:-1])) * ds))
    y = np.concatenate(([0.0], np.cumsum(np.sin(psi[:-1])) * ds))
    keep = np.arange(0, s.size, round(spacing / ds))
    return x[keep], y[keep], kappa[keep]


def scattered(spacing: float, scatter: float, seed: int = 3):
    x, y, kappa = road(spacing)
    rng = np.random.default_rng(seed)
    return x + rng.normal(0.0, scatter, x.size), y + rng.normal(0.0, scatter, x.size), kappa


@pytest.mark.parametrize("spacing", [0.1, 0.5, 2.0])
@pytest.mark.parametrize("scatter", [0.005, 0.02])
def test_the_scatter_is_read_from_the_points(spacing, scatter):
    x, y, _ = scattered(spacing, scatter)
    assert point_scatter_m(x, y) == pytest.approx(scatter, rel=0.2)


def test_points_on_a_curve_scatter_by_their_rounding_only():
    x, y, _ = road(0.5)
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


def test_a_path_on_a_curve_keeps_the_fixed_window_and_its_curvature():
    x, y, _ = road(0.5)
    auto = ReferencePath.from_points(x, y)
    fixed = ReferencePath.from_points(x, y, curvature_half_window_m=CURVATURE_HALF_WINDOW_M)
    assert auto.curvature_half_window_m == CURVATURE_HALF_WINDOW_M
    np.testing.assert_array_equal(auto.curvature_1pm, fixed.curvature_1pm)
    np.testing.assert_array_equal(auto.heading_rad, fixed.heading_rad)


@pytest.mark.parametrize(("spacing", "scatter"), [(0.5, 0.01), (0.5, 0.03), (2.0, 0.03),
                                                  (0.1, 0.02)])
def test_the_widened_fit_keeps_the_curvature_noise_near_its_target(spacing, scatter):
    """1 cm at 0.5 m is a good RTK track at 90 km/h; 2 cm at 0.1 m one recorded at 50 Hz
    while creeping (its headings are taken over chords of several segments)."""
    x, y, kappa = scattered(spacing, scatter)
    auto = ReferencePath.from_points(x, y)
    fixed = ReferencePath.from_points(x, y, curvature_half_window_m=CURVATURE_HALF_WINDOW_M)
    inner = (auto.s_m > 30.0) & (auto.s_m < auto.length_m - 30.0)
    err_auto = np.sqrt(np.mean((auto.curvature_1pm - kappa)[inner] ** 2))
    err_fixed = np.sqrt(np.mean((fixed.curvature_1pm - kappa)[inner] ** 2))
    assert auto.curvature_half_window_m > CURVATURE_HALF_WINDOW_M
    assert err_auto < 2.0 * MAX_CURVATURE_NOISE_1PM
    assert err_auto < err_fixed / 8.0


def test_the_window_is_the_least_that_keeps_the_noise_and_within_its_bounds():
    assert fit_half_window_m(0.0, 2.0) == 2.0
    w = fit_half_window_m(0.01, 2.0)
    assert (3.0 / math.sqrt(2.0)) * 0.01 / w**2 == pytest.approx(MAX_CURVATURE_NOISE_1PM)
    assert fit_half_window_m(10.0, 2.0) == 25.0


def test_chords_span_several_segments_only_where_the_points_crowd_their_scatter():
    assert chord_segments(0.01, 0.5) == 1
    assert chord_segments(0.02, 0.1) == 6
    assert chord_segments(0.0, 0.1) == 1
    assert chord_segments(0.02, 0.0) == 1


def test_the_fitted_headings_scatter_as_heading_noise_says():
    x, y, _ = road(0.5)
    rng = np.random.default_rng(11)
    errors = []
    for _ in range(20):
        xn, yn = x + rng.normal(0.0, 0.01, x.size), y + rng.normal(0.0, 0.01, x.size)
        clean = ReferencePath.from_points(x, y, curvature_half_window_m=6.0)
        noisy = ReferencePath.from_points(xn, yn, curvature_half_window_m=6.0)
        errors.append((noisy.heading_rad - clean.heading_rad)[40:-40])
    assert np.std(np.concatenate(errors)) == pytest.approx(heading_noise_rad(0.01, 6.0), rel=0.2)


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
    assert stds["clean"] == pytest.approx((0.03, 0.003), rel=1e-6)
    assert stds["scattered"][0] == pytest.approx(math.hypot(0.03, path.point_scatter_m))
    assert stds["scattered"][1] == pytest.approx(
        math.hypot(0.003, heading_noise_rad(path.point_scatter_m, path.curvature_half_window_m)))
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
