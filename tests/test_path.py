"""The reference path: geometry, windowed projection, sampling and the CSV format."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from scipy.special import fresnel

from controller.law.path import ReferencePath, wrap_angle_rad
from controller.law.path_file import format_csv, load_csv, parse_csv, write_csv


def arc(radius: float, length: float, spacing: float = 0.5, left: bool = True):
    phi = np.linspace(0.0, length / radius, round(length / spacing) + 1)
    sign = 1.0 if left else -1.0
    return radius * np.sin(phi), sign * radius * (1.0 - np.cos(phi)), phi * sign


def straight(length: float = 100.0, spacing: float = 1.0, heading: float = 0.0):
    s = np.arange(0.0, length + spacing / 2, spacing)
    return s * math.cos(heading), s * math.sin(heading)


# --- geometry ---------------------------------------------------------------------------------


@pytest.mark.parametrize("radius", [15.0, 50.0, 400.0])
@pytest.mark.parametrize("left", [True, False])
def test_curvature_of_a_circle_is_one_over_its_radius(radius, left):
    x, y, phi = arc(radius, 0.8 * math.pi * radius, left=left)
    path = ReferencePath.from_points(x, y)
    expected = (1.0 if left else -1.0) / radius
    np.testing.assert_allclose(path.curvature_1pm, expected, rtol=1e-4)
    np.testing.assert_allclose(path.heading_rad, phi, atol=1e-6)
    assert path.length_m == pytest.approx(0.8 * math.pi * radius, rel=1e-4)


def test_curvature_of_a_clothoid_is_recovered_exactly_in_the_interior():
    # x + i y = A * (C(t) + i S(t)) * sqrt(pi): curvature = s / A^2 along arc length s.
    a = 40.0
    s = np.linspace(0.0, 120.0, 481)
    sf, cf = fresnel(s / (a * math.sqrt(math.pi)))
    x, y = a * math.sqrt(math.pi) * cf, a * math.sqrt(math.pi) * sf
    path = ReferencePath.from_points(x, y, curvature_half_window_m=5.0)
    inner = slice(40, -40)
    np.testing.assert_allclose(path.curvature_1pm[inner], (path.s_m / a**2)[inner], atol=2e-5)


def test_a_straight_has_zero_curvature_and_its_own_heading():
    x, y = straight(heading=2.5)
    path = ReferencePath.from_points(x, y)
    np.testing.assert_allclose(path.curvature_1pm, 0.0, atol=1e-12)
    np.testing.assert_allclose(path.heading_rad, 2.5, atol=1e-12)


def test_heading_is_continuous_across_the_minus_pi_plus_pi_seam():
    x, y, _ = arc(20.0, 2.5 * math.pi * 20.0)
    path = ReferencePath.from_points(x, y)
    assert np.all(np.diff(path.heading_rad) > 0.0)
    assert path.heading_rad[-1] == pytest.approx(2.5 * math.pi, abs=1e-6)


def test_a_wider_window_smooths_noisy_points():
    rng = np.random.default_rng(7)
    x, y, _ = arc(50.0, 300.0)
    xn, yn = x + rng.normal(0.0, 0.01, x.size), y + rng.normal(0.0, 0.01, x.size)
    raw = ReferencePath.from_points(xn, yn, curvature_half_window_m=0.0)
    smooth = ReferencePath.from_points(xn, yn, curvature_half_window_m=10.0)
    inner = slice(30, -30)
    err_raw = np.std(raw.curvature_1pm[inner] - 0.02)
    err_smooth = np.std(smooth.curvature_1pm[inner] - 0.02)
    assert err_smooth < 5e-4 < err_raw
    assert err_smooth < err_raw / 50.0


def test_arrays_are_read_only():
    x, y = straight()
    path = ReferencePath.from_points(x, y)
    with pytest.raises(ValueError):
        path.curvature_1pm[0] = 1.0
    x[0] = 99.0  # the caller's array is copied, not shared
    assert path.x_m[0] == 0.0


# --- projection -------------------------------------------------------------------------------


def test_projection_on_a_straight_gives_signed_lateral_error_left_positive():
    x, y = straight()
    path = ReferencePath.from_points(x, y)
    left = path.project(30.25, 1.5)
    assert left.lateral_error_m == pytest.approx(1.5)
    assert (left.x_m, left.y_m, left.s_m) == pytest.approx((30.25, 0.0, 30.25))
    assert left.heading_rad == pytest.approx(0.0) and left.curvature_1pm == 0.0
    right = path.project(30.25, -0.7, hint_index=left.index)
    assert right.lateral_error_m == pytest.approx(-0.7) and not right.full_scan


def test_projection_on_a_circle_measures_the_radial_offset():
    radius = 60.0
    x, y, _ = arc(radius, 250.0)
    path = ReferencePath.from_points(x, y)
    centre = np.array([0.0, radius])
    for angle, offset in [(0.5, 2.0), (1.5, -3.0), (3.0, 0.4)]:
        r = radius - offset  # left of a left turn is inside the circle
        point = centre + r * np.array([math.sin(angle), -math.cos(angle)])
        proj = path.project(*point)
        # Feet lie on the chords: within the sagitta 0.5^2 / (8 R) of the true circle, and
        # along the chord within |offset| times half the chord's angle of the radial foot.
        assert proj.lateral_error_m == pytest.approx(offset, abs=1e-3)
        assert proj.s_m == pytest.approx(radius * angle, abs=abs(offset) * 0.5 / radius)
        assert proj.heading_rad == pytest.approx(angle, abs=abs(offset) * 0.5 / radius**2)
        assert proj.curvature_1pm == pytest.approx(1.0 / radius, rel=1e-4)


def test_windowed_projection_agrees_with_a_full_scan_along_a_drive():
    x, y, _ = arc(40.0, 200.0)
    path = ReferencePath.from_points(x, y)
    rng = np.random.default_rng(3)
    hint = path.project(x[0], y[0]).index
    for k in range(0, x.size, 7):
        px, py = x[k] + rng.normal(0, 1.0), y[k] + rng.normal(0, 1.0)
        windowed = path.project(px, py, hint)
        full = path.project(px, py)
        assert not windowed.full_scan and full.full_scan
        assert windowed.index == full.index
        assert windowed.lateral_error_m == pytest.approx(full.lateral_error_m, abs=1e-12)
        hint = windowed.index


@pytest.mark.parametrize("window_m", [0.4, 3.0, 25.0, 1e6])
def test_the_window_searched_is_the_hint_s_arc_length_window_at_every_hint(window_m):
    """The per-hint windows a path keeps: every hint (the two ends included) and every width,
    widths beyond the cache's few included, against the window computed from its definition."""
    x, y, _ = arc(40.0, 120.0, spacing=0.7)
    path = ReferencePath.from_points(x, y)
    s, n_pts = path.s_m, path.point_count
    for width in (1.0, 2.0, 4.0, 8.0, window_m):  # more widths than the cache keeps
        for hint in (0, 1, n_pts // 2, n_pts - 3, n_pts - 2):
            s0 = s[hint]
            # from the segment holding s0 - w to the first segment starting at or past s0 + w
            lo = max((j for j in range(n_pts) if s[j] <= s0 - width), default=0)
            hi = min((i for i in range(n_pts) if s[i] >= s0 + width), default=n_pts) + 1
            expected = (min(lo, hint), max(min(hi, n_pts - 1), hint + 1))
            assert path._window(hint, width) == expected, (width, hint)


def test_a_stale_hint_falls_back_to_a_full_scan():
    x, y = straight(500.0)
    path = ReferencePath.from_points(x, y)
    proj = path.project(400.2, 0.3, hint_index=10, window_m=25.0)
    assert proj.full_scan
    assert proj.s_m == pytest.approx(400.2) and proj.lateral_error_m == pytest.approx(0.3)


def test_the_hint_keeps_the_projection_on_the_current_lap():
    radius = 30.0
    x, y, _ = arc(radius, 2.5 * 2.0 * math.pi * radius)
    path = ReferencePath.from_points(x, y)
    lap = 2.0 * math.pi * radius
    first = path.project(x[10], y[10] + 0.5)
    assert first.s_m < lap  # the earliest pass wins a full scan
    hint = path.index_at_s(lap + 5.0 - 1.0)
    on_second = path.project(x[10], y[10] + 0.5, hint)
    assert on_second.s_m == pytest.approx(first.s_m + lap, abs=1e-2)
    assert not on_second.full_scan


@pytest.mark.parametrize("window_m", [3.0, 25.0])
def test_the_foot_near_a_hint_is_the_windowed_projection_where_the_path_passes_once(window_m):
    """foot_near walks from the hint with project's arithmetic and tie rule: the same segment
    and the same foot point, bit for bit, near a circle, a lane change and both ends of the
    path, and project's own answer for a query far from the hint."""
    radius = 30.0
    ax, ay, _ = arc(radius, 0.9 * 2.0 * math.pi * radius)
    s = np.arange(0.0, 200.0, 0.5)
    lane = 3.5 / (1.0 + np.exp(-(s - 100.0) / 8.0))
    rng = np.random.default_rng(3)
    for x, y in ((ax, ay), (s, lane)):
        path = ReferencePath.from_points(x, y)
        n_seg = path.point_count - 1
        for _ in range(300):
            h = int(rng.integers(0, n_seg))
            if rng.random() < 0.1:
                h = 0 if rng.random() < 0.5 else n_seg - 1  # at an end
            if rng.random() < 0.9:  # near the hint's point, a preview point's few metres off
                xq = float(x[h] + rng.normal(0.0, 3.0))
                yq = float(y[h] + rng.normal(0.0, 3.0))
            else:  # anywhere: the walk leaves the window
                xq, yq = float(rng.uniform(-40.0, 200.0)), float(rng.uniform(-10.0, 70.0))
            j, t, raw_t = path.foot_near(xq, yq, h, window_m)
            p = path.project(xq, yq, h, window_m)
            assert j == p.index
            assert path.foot(j, t) == (p.x_m, p.y_m)
            assert path.beyond_end(j, raw_t) == (p.off_end and p.s_m >= path.length_m)


def test_the_foot_near_a_hint_is_the_windowed_projection_on_a_coarse_polygon():
    """Long segments and sharp corners: on the inner side of a corner two segments hold a
    perpendicular foot and the nearer one need not be the first met; at a convex corner the
    foot is the vertex. foot_near agrees with project there too (and its hint may be a few
    segments off)."""
    rng = np.random.default_rng(11)
    heading = np.cumsum(rng.uniform(-0.9, 0.9, 30))  # turns up to 50 degrees
    x = np.concatenate([[0.0], np.cumsum(6.0 * np.cos(heading))])
    y = np.concatenate([[0.0], np.cumsum(6.0 * np.sin(heading))])
    path = ReferencePath.from_points(x, y, curvature_half_window_m=0.0)
    n_seg = path.point_count - 1
    checked = 0
    for _ in range(3000):
        s_q = float(rng.uniform(0.0, path.length_m))
        on = path.sample(s_q)
        off = float(rng.normal(0.0, 1.0))
        xq = on.x_m - off * math.sin(on.heading_rad)
        yq = on.y_m + off * math.cos(on.heading_rad)
        h = min(max(on.index + int(rng.integers(-3, 4)), 0), n_seg - 1)
        p = path.project(xq, yq, h, 25.0)
        if abs(p.s_m - s_q) > 12.0:
            continue  # the query is nearer to another part of the polygon: two passes
        j, t, raw_t = path.foot_near(xq, yq, h, 25.0)
        assert (j, path.foot(j, t)) == (p.index, (p.x_m, p.y_m)), (xq, yq, h)
        assert path.beyond_end(j, raw_t) == (p.off_end and p.s_m >= path.length_m)
        checked += 1
    assert checked > 2000


def test_the_foot_near_a_hint_stays_on_the_hint_s_pass_of_a_hairpin():
    """Where the path comes back within the window, the walk keeps to the pass it started on
    (the nearest point of the window may lie on the other one)."""
    x = np.concatenate([np.arange(0.0, 20.0, 0.5), 20.0 + 1.5 * np.sin(np.linspace(0, np.pi, 9)),
                        np.arange(19.5, -0.1, -0.5)])
    y = np.concatenate([np.zeros(40), 1.5 - 1.5 * np.cos(np.linspace(0, np.pi, 9)),
                        np.full(40, 3.0)])
    path = ReferencePath.from_points(x, y)
    h = path.index_at_s(10.0)
    j, t, _ = path.foot_near(10.0, 2.0, h, 25.0)  # 1 m from the other pass, 2 m from this one
    assert path.foot(j, t) == pytest.approx((10.0, 0.0))
    assert path.project(10.0, 2.0, h, 25.0).y_m == pytest.approx(3.0)


def test_the_foot_near_a_hint_descends_to_the_earlier_of_two_equally_near_neighbours():
    """From a hint farther than both of its neighbours, which are equally near, the walk goes
    back along the path, as project's tie rule would choose; here the two ways lead to two
    passes exactly as near (1 m), so the other way would give the other pass's foot."""
    x = [-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]
    y = [-5.0, 0.5, 2.0, 2.0, 0.5, -5.0]
    path = ReferencePath.from_points(x, y, curvature_half_window_m=0.0)
    j, t, raw_t = path.foot_near(0.0, 0.0, 2, 25.0)  # from the segment (-1, 2)-(1, 2)
    p = path.project(0.0, 0.0, 2, 25.0)
    assert (j, path.foot(j, t)) == (p.index, (p.x_m, p.y_m)) == (0, pytest.approx((-1.0, 0.0)))
    assert raw_t == t


def test_a_path_survives_pickling_with_the_same_projections():
    """The path keeps memoryviews of its arrays for foot_near (they cannot be pickled): a
    pickled path is rebuilt from its arrays and answers as the original."""
    x, y, _ = arc(40.0, 150.0)
    path = ReferencePath.from_points(x, y, np.full(x.size, 12.0))
    back = pickle.loads(pickle.dumps(path))
    for name in ("x_m", "y_m", "s_m", "heading_rad", "curvature_1pm", "speed_mps"):
        np.testing.assert_array_equal(getattr(back, name), getattr(path, name))
        assert not getattr(back, name).flags.writeable
    assert back.curvature_half_window_m == path.curvature_half_window_m
    assert back.point_scatter_m == path.point_scatter_m
    for hint in (0, 40, 150, path.point_count - 2):
        q = (float(x[hint]) + 0.7, float(y[hint]) - 0.4)
        assert back.foot_near(*q, hint) == path.foot_near(*q, hint)
        assert back.project(*q, hint) == path.project(*q, hint)


def test_off_end_is_flagged_before_the_start_and_beyond_the_end():
    x, y = straight(50.0)
    path = ReferencePath.from_points(x, y)
    assert path.project(-3.0, 0.0).off_end
    beyond = path.project(60.0, 1.0)
    assert beyond.off_end and beyond.s_m == pytest.approx(50.0)
    assert not path.project(25.0, 1.0).off_end


def test_heading_error_is_wrapped():
    x, y = straight(heading=math.pi - 0.05)
    path = ReferencePath.from_points(x, y)
    proj = path.project(*(np.array([x[20], y[20]])))
    assert proj.heading_error_rad(-math.pi + 0.05) == pytest.approx(0.1)
    assert proj.heading_error_rad(proj.heading_rad + 4 * math.pi - 0.2) == pytest.approx(-0.2)
    assert wrap_angle_rad(3 * math.pi) == pytest.approx(-math.pi)


@pytest.mark.parametrize("args", [(math.nan, 0.0), (0.0, math.inf)])
def test_projection_refuses_a_non_finite_point(args):
    x, y = straight()
    with pytest.raises(ValueError, match="finite"):
        ReferencePath.from_points(x, y).project(*args)


@pytest.mark.parametrize("hint", [-1, 100, 2.0, True])
def test_projection_refuses_a_bad_hint(hint):
    x, y = straight()
    with pytest.raises(ValueError, match="hint_index"):
        ReferencePath.from_points(x, y).project(1.0, 0.0, hint)


# --- sampling ---------------------------------------------------------------------------------


def test_sample_interpolates_position_heading_curvature_and_speed():
    x, y, _ = arc(50.0, 100.0)
    speed = np.linspace(10.0, 20.0, x.size)
    path = ReferencePath.from_points(x, y, speed)
    smp = path.sample(40.0)
    assert (smp.x_m, smp.y_m) == pytest.approx((50.0 * math.sin(0.8), 50.0 * (1 - math.cos(0.8))),
                                                abs=1e-3)
    assert smp.heading_rad == pytest.approx(0.8, abs=1e-4)
    assert smp.curvature_1pm == pytest.approx(0.02, rel=1e-4)
    assert smp.speed_mps == pytest.approx(14.0, abs=1e-3)
    end = path.sample(path.length_m)
    assert (end.x_m, end.y_m) == pytest.approx((x[-1], y[-1]))


@pytest.mark.parametrize("s", [-0.1, 1e9, math.nan])
def test_sample_refuses_arc_length_outside_the_path(s):
    x, y = straight()
    with pytest.raises(ValueError, match="s_m"):
        ReferencePath.from_points(x, y).sample(s)


# --- construction errors ----------------------------------------------------------------------


def test_from_points_names_the_offending_point():
    x, y = straight()
    y[7] = math.nan
    with pytest.raises(ValueError, match="point 7: y_m is not finite"):
        ReferencePath.from_points(x, y)
    x, y = straight()
    x[5], y[5] = x[4], y[4]
    with pytest.raises(ValueError, match=r"point 5: point repeats the previous point \(point 4\)"):
        ReferencePath.from_points(x, y)
    with pytest.raises(ValueError, match="point 2: speed_mps is negative"):
        ReferencePath.from_points(x[:4] * 10, y[:4], [1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="at least 3 points"):
        ReferencePath.from_points([0.0, 20.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="shorter than the minimum"):
        ReferencePath.from_points([0.0, 1.0, 2.0], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="equal length"):
        ReferencePath.from_points([0.0, 1.0, 2.0], [0.0, 0.0])


# --- CSV --------------------------------------------------------------------------------------


def test_csv_round_trip_is_exact(tmp_path):
    x, y, _ = arc(33.3, 120.0, spacing=0.37)
    path = ReferencePath.from_points(x, y, np.full(x.size, 16.7))
    file = tmp_path / "p.csv"
    write_csv(path, file, comments=["generated by a test", "second line"])
    back = load_csv(file)
    np.testing.assert_array_equal(back.x_m, path.x_m)
    np.testing.assert_array_equal(back.y_m, path.y_m)
    np.testing.assert_array_equal(back.speed_mps, path.speed_mps)
    assert file.read_text().startswith("# generated by a test\n# second line\nx_m,y_m,speed_mps\n")
    no_speed = ReferencePath.from_points(x, y)
    assert parse_csv(format_csv(no_speed)).speed_mps is None


def test_csv_allows_comments_blank_lines_spaces_and_a_bom(tmp_path):
    text = "\ufeff# survey of the test track\n\n x_m , y_m \n0,0\n  # halfway\n10, 0\n\n20,0.5\n"
    file = tmp_path / "p.csv"
    file.write_text(text, encoding="utf-8")
    path = load_csv(file)
    assert path.point_count == 3 and path.y_m[2] == 0.5


@pytest.mark.parametrize(
    ("text", "line", "reason"),
    [
        ("x,y\n0,0\n", 1, "header must be"),
        ("# c\n\nx_m,y_m,v\n0,0,1\n", 3, "header must be"),
        ("x_m,y_m\n0,0\n1,2,3\n", 3, "expected 2 fields"),
        ("x_m,y_m,speed_mps\n0,0,1\n5,0\n", 3, "expected 3 fields"),
        ("x_m,y_m\n0,0\n5,abc\n", 3, "y_m is not a number"),
        ("x_m,y_m\n0,0\n5,0\n#\nnan,1\n", 5, "x_m is not finite"),
        ("x_m,y_m\n0,0\n5,-inf\n", 3, "y_m is not finite"),
        ("x_m,y_m\n0,0\n5,\n", 3, "y_m is not a number"),
        ("x_m,y_m\n0,0\n5,0\n5,0\n20,0\n", 4, "repeats the previous point"),
        ("x_m,y_m,speed_mps\n0,0,1\n5,0,-2\n20,0,1\n", 3, "speed_mps is negative"),
        ("x_m,y_m\n0,0\n50,0\n", 3, "at least 3 points"),
        ("x_m,y_m\n0,0\n1,0\n2,0\n", 4, "shorter than the minimum"),
        # finite, but the arc length overflowed (inf) and the headings were NaN: accepted
        ("x_m,y_m\n0,0\n1e308,0\n-1e308,0\n", 3, r"x_m is beyond \+-1e\+06 m"),
        ("x_m,y_m\n0,0\n5,0\n10,-1000000.5\n", 4, "y_m is beyond"),
    ],
)
def test_csv_errors_name_the_line(text, line, reason):
    with pytest.raises(ValueError, match=rf"^track\.csv:{line}:.*{reason}"):
        parse_csv(text, source="track.csv")


def test_csv_without_a_header_is_refused():
    with pytest.raises(ValueError, match="no header"):
        parse_csv("# only a comment\n\n", source="empty.csv")


def test_csv_that_is_not_utf8_names_the_line(tmp_path):
    file = tmp_path / "bad.csv"
    file.write_bytes(b"x_m,y_m\n0,0\n1,\xff\n")
    with pytest.raises(ValueError, match=r"bad\.csv:3: not UTF-8"):
        load_csv(file)


def test_csv_minimum_length_is_a_parameter():
    text = "x_m,y_m\n0,0\n1,0\n2,0\n"
    assert parse_csv(text, min_length_m=1.0).length_m == pytest.approx(2.0)
