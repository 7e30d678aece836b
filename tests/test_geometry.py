"""Scenario geometry: generated paths, their peak demand, the ISO 3888-1 layout, cone strikes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.cones import (
    cone_strikes,
    cone_strikes_from_corners,
    corridor_line,
    corridors_left,
    footprint_corners,
    iso3888_1_centreline,
    iso3888_1_layout,
)
from hil.geometry import (
    FalconeTanhPath,
    LateralProfile,
    Transition,
    circle,
    double_lane_change,
    lateral_step,
    peak_lateral_acceleration_mps2,
)

G = 9.81
KMH60, KMH80 = 60.0 / 3.6, 80.0 / 3.6


# --- double lane change -----------------------------------------------------------------------


def test_double_lane_change_geometry_is_as_documented():
    dlc = double_lane_change()
    assert dlc.x_start_m == 0.0 and dlc.length_x_m == pytest.approx(250.0)
    first, back = dlc.transitions
    assert (first.x_start_m, first.length_m) == (50.0, 50.0)
    assert (back.x_start_m, back.length_m) == (130.0, 50.0)
    y, dy, ddy = dlc.offset(np.array([0.0, 49.9, 100.0, 129.9, 180.1, 250.0]))
    np.testing.assert_allclose(y, [0.0, 0.0, 3.5, 3.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(dy, 0.0, atol=1e-12)
    np.testing.assert_allclose(ddy, 0.0, atol=1e-12)
    path = dlc.path()
    assert np.max(path.y_m) == pytest.approx(3.5)
    assert np.max(np.diff(path.x_m)) <= 0.5 + 1e-12


def test_quintic_transitions_have_continuous_heading_and_curvature():
    dlc = double_lane_change()
    for tr in dlc.transitions:
        for x_edge in (tr.x_start_m, tr.x_end_m):
            _, dy, ddy = dlc.offset(np.array([x_edge - 1e-6, x_edge + 1e-6]))
            # y' ~ t^2 and y'' ~ t from either side: no jump, unlike the cosine below.
            np.testing.assert_allclose(dy, 0.0, atol=1e-12)
            np.testing.assert_allclose(ddy, 0.0, atol=1e-8)
    cosine = double_lane_change(shape="cosine")
    _, _, ddy = cosine.offset(np.array([50.0 - 1e-6, 50.0 + 1e-6]))
    assert ddy[0] == 0.0 and ddy[1] == pytest.approx(math.pi**2 / 2 * 3.5 / 50.0**2)


def test_the_analytic_derivatives_match_finite_differences():
    for profile in (double_lane_change(), double_lane_change(shape="cosine"), FalconeTanhPath()):
        x = np.linspace(51.0, 129.0, 300)
        h = 1e-4
        y_plus, y_minus = profile.offset(x + h)[0], profile.offset(x - h)[0]
        y0, dy, ddy = profile.offset(x)
        np.testing.assert_allclose(dy, (y_plus - y_minus) / (2 * h), atol=1e-7)
        np.testing.assert_allclose(ddy, (y_plus - 2 * y0 + y_minus) / h**2, atol=1e-4)


def test_peak_curvature_of_the_lane_change_against_its_closed_form_bound():
    h, length = 3.5, 50.0
    quintic = double_lane_change().peak_curvature_1pm
    cosine = double_lane_change(shape="cosine").peak_curvature_1pm
    # max |y''| = 10/sqrt(3) h / L^2 at t = (3 - sqrt(3))/6, where y' = 5/6 h/L != 0: kappa is
    # a little less than y'' there.
    bound = 10.0 / math.sqrt(3.0) * h / length**2
    assert 0.99 * bound < quintic < bound
    assert quintic == pytest.approx(8.042e-3, abs=1e-6)
    # The cosine peaks at the transition's ends, where y' = 0: exactly pi^2/2 h / L^2.
    assert cosine == pytest.approx(math.pi**2 / 2.0 * h / length**2, rel=1e-6)


def test_the_sampled_path_reproduces_the_exact_peak_curvature():
    dlc = double_lane_change()
    path = dlc.path()
    assert np.max(np.abs(path.curvature_1pm)) == pytest.approx(dlc.peak_curvature_1pm, rel=0.01)
    # And along the path, not only at the peak; the fit rounds off the curvature's kinks at the
    # transitions' ends (y'' grows linearly from 0 there) a little.
    error = path.curvature_1pm - dlc.curvature_1pm(path.x_m)
    assert np.sqrt(np.mean(error**2)) < 1e-4 and np.max(np.abs(error)) < 1e-3


def test_peak_demand_of_the_paper_lane_change_is_near_0_4_g_at_80_kmh():
    dlc = double_lane_change()
    path = dlc.path()
    assert peak_lateral_acceleration_mps2(path, KMH60) == pytest.approx(
        KMH60**2 * dlc.peak_curvature_1pm, rel=0.01)
    demand_80 = peak_lateral_acceleration_mps2(path, KMH80)
    assert demand_80 == pytest.approx(3.95, abs=0.02)
    assert demand_80 < 0.6 * G and peak_lateral_acceleration_mps2(path, KMH60) < 0.4 * G


def test_peak_demand_uses_the_path_speed_when_none_is_given():
    path = double_lane_change().path(speed_mps=KMH80)
    assert peak_lateral_acceleration_mps2(path) == pytest.approx(
        peak_lateral_acceleration_mps2(path, KMH80))
    with pytest.raises(ValueError, match="no speed"):
        peak_lateral_acceleration_mps2(double_lane_change().path())


# --- Falcone et al. 2007 ----------------------------------------------------------------------


def test_falcone_path_has_its_published_shape_and_heading():
    f = FalconeTanhPath()
    y, _, _ = f.offset(np.array([0.0, 150.0]))
    assert abs(y[0]) < 2.1e-3 and y[1] == pytest.approx(4.05 - 5.7, abs=1e-6)
    # The paper's own heading: psi = atan(dy1 sech^2 z1 1.2/dx1 - dy2 sech^2 z2 1.2/dx2).
    x = np.linspace(0.0, 150.0, 601)
    z1 = 2.4 / 25.0 * (x - 27.19) - 1.2
    z2 = 2.4 / 21.95 * (x - 56.46) - 1.2
    psi = np.arctan(4.05 / np.cosh(z1) ** 2 * 1.2 / 25.0 - 5.7 / np.cosh(z2) ** 2 * 1.2 / 21.95)
    np.testing.assert_allclose(np.arctan(f.offset(x)[1]), psi, atol=1e-12)


def test_falcone_path_is_a_stress_scenario():
    f = FalconeTanhPath()
    assert f.peak_curvature_1pm == pytest.approx(0.0271, abs=2e-4)
    path = f.path()
    assert np.max(np.abs(path.curvature_1pm)) == pytest.approx(f.peak_curvature_1pm, rel=0.02)
    demand = peak_lateral_acceleration_mps2(path, KMH60)
    assert demand == pytest.approx(7.5, abs=0.15)
    assert demand > 0.6 * G


# --- circle and step --------------------------------------------------------------------------


@pytest.mark.parametrize("radius", [20.0, 100.0, 500.0])
@pytest.mark.parametrize("left", [True, False])
def test_curvature_of_the_circle_is_one_over_r(radius, left):
    path = circle(radius, 1.5 * 2 * math.pi * radius if radius < 200 else 400.0, left=left)
    sign = 1.0 if left else -1.0
    np.testing.assert_allclose(path.curvature_1pm, sign / radius, rtol=1e-4)
    np.testing.assert_allclose(np.hypot(path.x_m, path.y_m - sign * radius), radius, rtol=1e-12)
    assert peak_lateral_acceleration_mps2(path, 10.0) == pytest.approx(100.0 / radius, rel=1e-4)


def test_lateral_step_moves_the_path_sideways_by_the_offset():
    step = lateral_step(-1.2)
    assert step.length_x_m == pytest.approx(205.0)
    (tr,) = step.transitions
    assert (tr.x_start_m, tr.length_m) == (50.0, 5.0)
    y, _, _ = step.offset(np.array([0.0, 49.0, 56.0, 205.0]))
    np.testing.assert_allclose(y, [0.0, 0.0, -1.2, -1.2], atol=1e-12)
    path = step.path()
    assert path.y_m[-1] == pytest.approx(-1.2)
    assert step.peak_curvature_1pm <= 10.0 / math.sqrt(3.0) * 1.2 / 25.0


def test_profiles_are_validated():
    with pytest.raises(ValueError, match="shape"):
        double_lane_change(shape="linear")
    with pytest.raises(ValueError, match="transition_m"):
        double_lane_change(transition_m=0.0)
    with pytest.raises(ValueError, match="overlaps"):
        LateralProfile(0.0, 100.0, 0.0, (Transition(10.0, 50.0, 0.0, 1.0),
                                         Transition(40.0, 20.0, 1.0, 0.0)))
    with pytest.raises(ValueError, match="y_from_m"):
        LateralProfile(0.0, 100.0, 0.0, (Transition(10.0, 20.0, 0.5, 1.0),))
    with pytest.raises(ValueError, match="radius_m"):
        circle(-5.0, 100.0)


# --- ISO 3888-1 layout ------------------------------------------------------------------------


def test_iso_layout_sections_and_widths_follow_the_standard():
    w = 1.8
    layout = iso3888_1_layout(w, x_start_m=50.0)
    s1, s3, s5, s6 = layout.corridors
    assert [c.length_m for c in layout.corridors] == pytest.approx([15.0, 25.0, 15.0, 15.0])
    assert s3.x_start_m - s1.x_end_m == pytest.approx(30.0)   # section 2
    assert s5.x_start_m - s3.x_end_m == pytest.approx(25.0)   # section 4
    assert s6.x_end_m - s1.x_start_m == pytest.approx(125.0)
    assert s1.width_m == pytest.approx(1.1 * w + 0.25)
    assert s3.width_m == pytest.approx(1.2 * w + 0.25)
    assert s5.width_m == pytest.approx(1.3 * w + 0.25) == s6.width_m
    assert s1.centre_y_m == pytest.approx(0.0)
    assert s1.y_right_m == s5.y_right_m == s6.y_right_m
    assert s3.y_right_m - s1.y_right_m == pytest.approx(3.5)
    assert s3.centre_y_m == pytest.approx(3.5 + 0.05 * w)


def test_iso_cones_stand_outside_the_limits_at_most_the_spacing_apart():
    layout = iso3888_1_layout(1.8, cone_spacing_m=5.0, cone_base_radius_m=0.15)
    xy = layout.cones_xy_m
    assert layout.cone_count == 2 * 4 + 2 * 6 + 2 * 7
    for k, c in enumerate(layout.corridors):
        mine = xy[layout.cone_corridor == k]
        outside = np.minimum(np.abs(mine[:, 1] - c.y_right_m), np.abs(mine[:, 1] - c.y_left_m))
        np.testing.assert_allclose(outside, 0.15)
        assert np.all((mine[:, 1] < c.y_right_m) | (mine[:, 1] > c.y_left_m))
    right_1 = np.sort(xy[(layout.cone_corridor == 0) & (xy[:, 1] < 0.0), 0])
    np.testing.assert_allclose(right_1, [50.0, 55.0, 60.0, 65.0])
    assert len({(round(x, 9), round(y, 9)) for x, y in xy}) == layout.cone_count


def test_the_iso_centreline_runs_through_every_corridor_centre():
    layout = iso3888_1_layout(1.8)
    line = iso3888_1_centreline(layout)
    for c in layout.corridors:
        x = np.linspace(c.x_start_m, c.x_end_m, 50)
        np.testing.assert_allclose(line.offset(x)[0], c.centre_y_m, atol=1e-12)
    assert peak_lateral_acceleration_mps2(line.path(), KMH60) > 0.6 * G


# --- cone strikes -----------------------------------------------------------------------------


def test_a_car_on_the_iso_centreline_strikes_nothing():
    layout = iso3888_1_layout(1.8)
    line = iso3888_1_centreline(layout)
    x = np.arange(0.0, line.x_end_m, 0.4)
    y, dy, _ = line.offset(x)
    strikes = cone_strikes(layout, x, y, np.arctan(dy), length_m=4.5, width_m=1.8)
    assert strikes.count == 0
    corners = footprint_corners(x, y, np.arctan(dy), 4.5, 1.8)
    assert corridors_left(layout, corners) == ()


def test_a_car_hugging_the_right_limit_strikes_every_right_cone_of_sections_1_5_6():
    layout = iso3888_1_layout(1.8)
    r = layout.cone_base_radius_m
    right = layout.corridors[0].y_right_m
    x = np.arange(0.0, 200.0, 0.4)
    # The right side of the car 5 cm into the cones' base circles, all along.
    y = np.full_like(x, right - r + 0.05 + 0.9)
    strikes = cone_strikes(layout, x, y, np.zeros_like(x), length_m=4.5, width_m=1.8)
    expected = np.flatnonzero(np.isclose(layout.cones_xy_m[:, 1], right - r))
    assert strikes.count == 4 + 7
    assert strikes.cone_indices == tuple(int(i) for i in expected)
    first_x = x[list(strikes.first_sample)]
    np.testing.assert_array_less(layout.cones_xy_m[expected, 0] - 2.25 - 0.4 - 1e-9, first_x)
    np.testing.assert_array_less(first_x, layout.cones_xy_m[expected, 0] - 2.25 + 0.4)
    corners = footprint_corners(x, y, np.zeros_like(x), 4.5, 1.8)
    # Section 3 is missed entirely (the car never changes lane), sections 1, 5, 6 are left.
    assert corridors_left(layout, corners) == (0, 1, 2, 3)


def test_a_cone_is_struck_within_its_base_radius_and_not_beyond():
    layout = iso3888_1_layout(1.8)
    cone = layout.cones_xy_m[0]
    r = layout.cone_base_radius_m
    x = np.linspace(cone[0] - 10.0, cone[0] + 2.0, 121)  # past cone 0, short of the next
    for gap, hit in ((r - 1e-3, 1), (r + 1e-3, 0)):
        # The car's left side passes the cone at ``gap`` from its centre.
        y = np.full_like(x, cone[1] - gap - 0.9)
        assert cone_strikes(layout, x, y, np.zeros_like(x), 4.5, 1.8).count == hit


def test_a_rotated_footprint_strikes_by_its_corner_and_order_of_corners_does_not_matter():
    layout = iso3888_1_layout(1.8)
    cone = layout.cones_xy_m[0]
    r = layout.cone_base_radius_m
    psi = math.radians(30.0)
    # Put the front-left corner just inside the cone's base circle.
    corner_local = np.array([2.25, 0.9])
    rot = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
    for distance, hit in ((0.9 * r, 1), (1.1 * r, 0)):
        away = np.array([math.cos(psi + 0.2), math.sin(psi + 0.2)])  # outward from the corner
        centre = cone - distance * away - rot @ corner_local
        corners = footprint_corners(np.array([centre[0]]), np.array([centre[1]]),
                                    np.array([psi]), 4.5, 1.8)
        assert cone_strikes_from_corners(layout, corners).count == hit
        assert cone_strikes_from_corners(layout, corners[:, ::-1, :]).count == hit


def test_centre_offset_moves_the_footprint_forward():
    corners = footprint_corners(np.array([0.0]), np.array([0.0]), np.array([math.pi / 2]),
                                4.0, 2.0, centre_ahead_m=1.0)
    np.testing.assert_allclose(corners[0], [[-1.0, 3.0], [1.0, 3.0], [1.0, -1.0], [-1.0, -1.0]],
                               atol=1e-12)


def test_bad_trajectories_are_refused():
    layout = iso3888_1_layout(1.8)
    with pytest.raises(ValueError, match="shape"):
        cone_strikes_from_corners(layout, np.zeros((5, 3, 2)))
    corners = footprint_corners(np.zeros(3), np.zeros(3), np.zeros(3), 4.5, 1.8)
    corners[1, 2, 0] = math.nan
    with pytest.raises(ValueError, match=r"corners_m\[1\]"):
        cone_strikes_from_corners(layout, corners)
    with pytest.raises(ValueError, match="vehicle_width_m"):
        iso3888_1_layout(0.0)


# --- a line planned inside the cones --------------------------------------------------------


def test_the_planned_iso_line_keeps_the_whole_car_inside_the_cones():
    layout = iso3888_1_layout(1.8)
    path = corridor_line(layout, 4.6, margin_m=0.15)
    strikes = cone_strikes(layout, path.x_m, path.y_m, path.heading_rad, length_m=4.6,
                           width_m=1.8)
    assert strikes.count == 0
    corners = footprint_corners(path.x_m, path.y_m, path.heading_rad, 4.6, 1.8)
    assert corridors_left(layout, corners) == ()
    # it starts on the first gate's centre and ends inside the last gate
    assert path.y_m[0] == pytest.approx(layout.corridors[0].centre_y_m, abs=1e-6)
    last = layout.corridors[-1]
    assert last.y_right_m + 0.9 <= path.y_m[-1] <= last.y_left_m - 0.9


def test_the_planned_iso_line_asks_less_than_0_4_g_at_60_kmh_where_the_centreline_asks_0_85():
    layout = iso3888_1_layout(1.8)
    planned = corridor_line(layout, 4.6)
    centre = iso3888_1_centreline(layout).path()
    assert KMH60**2 * np.abs(planned.curvature_1pm).max() < 0.4 * G
    assert KMH60**2 * np.abs(centre.curvature_1pm).max() > 0.8 * G


def test_a_line_through_a_gate_narrower_than_the_car_is_refused():
    layout = iso3888_1_layout(1.8)
    with pytest.raises(ValueError, match="narrower than the car"):
        corridor_line(layout, 4.6, margin_m=0.3)
    with pytest.raises(ValueError, match="vehicle_length_m"):
        corridor_line(layout, 0.0)
