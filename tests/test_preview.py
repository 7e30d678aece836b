"""Multi-point preview feed-forward (eqs. 26-35) and the output combination (eq. 36)."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest

from controller.law.model import VehicleParams, discretise, error_model, steady_state_closed_form
from controller.law.path import ReferencePath
from controller.law.preview import (
    PreviewGain,
    PreviewParams,
    PreviewResult,
    SteeringBlend,
    blend_steering,
    preview_gain_rad_per_m,
    preview_hints,
    preview_lead_m,
    preview_steering,
)

CAR = VehicleParams()
PARAMS = PreviewParams()


def circle_path(radius: float, left: bool) -> tuple[ReferencePath, float]:
    sign = 1.0 if left else -1.0
    length = min(2.0 * math.pi * radius * 0.9, 600.0)
    phi = np.linspace(0.0, length / radius, round(length / 0.5) + 1)
    path = ReferencePath.from_points(radius * np.sin(phi), sign * radius * (1.0 - np.cos(phi)))
    return path, sign


def straight_path(length: float = 400.0) -> ReferencePath:
    x = np.arange(0.0, length + 0.25, 0.5)
    return ReferencePath.from_points(x, np.zeros_like(x))


@pytest.mark.parametrize("radius", [100.0, 200.0, 500.0, 1000.0])
@pytest.mark.parametrize("left", [True, False])
@pytest.mark.parametrize("speed", [5.0, 16.7, 22.2, 30.0, 40.0])
def test_preview_steering_on_a_circle_is_the_steady_state_steering(radius, left, speed):
    path, sign = circle_path(radius, left)
    steady = steady_state_closed_form(CAR, speed, sign / radius)
    # Driving exactly on the circle, in the steady state: heading = tangent + e_psi_ss.
    phi = 0.1 * path.length_m / radius
    x, y = radius * math.sin(phi), sign * radius * (1.0 - math.cos(phi))
    psi = sign * phi + steady.heading_error_rad
    result = preview_steering(x, y, psi, speed, path, CAR)
    relative = result.steering_rad / steady.steering_rad - 1.0
    # First order in d/R (module docstring): the error is below (d_max / R)^2.
    assert abs(relative) <= (max(PARAMS.distances_m) / radius) ** 2
    if radius >= 1000.0:
        assert abs(relative) < 1e-3
    assert math.copysign(1.0, result.steering_rad) == sign


def test_the_vx_squared_of_eq_33_matters_at_speed():
    # With m (lf Cf - lr Cr) / (L Cf Cr) and no Vx^2 (as eq. 33 prints) the steady state at
    # 30 m/s would be missed by a factor; the restored term gives delta_ss.
    radius, speed = 500.0, 30.0
    steady = steady_state_closed_form(CAR, speed, 1.0 / radius)
    lf, lr, m, L = CAR.cg_to_front_m, CAR.cg_to_rear_m, CAR.mass_kg, CAR.wheelbase_m
    cf2, cr2 = 2 * CAR.cornering_stiffness_front_npr, 2 * CAR.cornering_stiffness_rear_npr
    printed = 2.0 * (L - m * (lf * cf2 - lr * cr2) / (L * cr2 * cf2))
    restored = 2.0 * (L - m * speed**2 * (lf * cf2 - lr * cr2) / (L * cr2 * cf2))
    assert steady.steering_rad * radius == pytest.approx(restored / 2.0, rel=1e-12)
    assert restored / printed > 1.4
    denominator = sum(g * d * (d + 2 * preview_lead_m(CAR, speed))
                      for g, d in zip(PARAMS.weights, PARAMS.distances_m, strict=True))
    assert preview_gain_rad_per_m(CAR, speed, PARAMS) == pytest.approx(restored / denominator)


def test_the_gain_is_eq_33_generalised_bit_for_bit_whatever_vehicle_and_points_come_in_turn():
    """The gain keeps its speed-independent factors for the last vehicle and preview points it
    was given: a change of either, and a change back, gives each pair's own gain, exactly as
    the formula written out in full gives it."""
    def written_out(car, speed, params):
        m, L = car.mass_kg, car.wheelbase_m
        lf, lr = car.cg_to_front_m, car.cg_to_rear_m
        cf2 = 2.0 * car.cornering_stiffness_front_npr
        cr2 = 2.0 * car.cornering_stiffness_rear_npr
        t_lead = lr - lf * m * speed**2 / (2.0 * car.cornering_stiffness_rear_npr * L)
        numerator = 2.0 * (lr + lf - m * speed**2 * (lf * cf2 - lr * cr2) / (L * cr2 * cf2))
        denominator = 0.0
        for g, d in zip(params.weights, params.distances_m, strict=True):
            denominator += g * d * (d + 2.0 * t_lead)
        return numerator / denominator

    heavy = VehicleParams(mass_kg=2100.0, cg_to_front_m=1.3, cornering_stiffness_rear_npr=9e4)
    far = PreviewParams(distance_m=11.0, multipliers=(1.0, 1.5), weights=(0.7, 0.3))
    for car, params in [(CAR, PARAMS), (heavy, PARAMS), (heavy, far), (CAR, far), (CAR, PARAMS),
                        (VehicleParams(), PreviewParams())]:  # equal, not the same, objects
        for speed in (3.0, 17.3, 29.9):
            assert preview_gain_rad_per_m(car, speed, params) == (
                written_out(car, speed, params))
    assert far.distances_m == (11.0, 16.5) and far.distances_m is far.distances_m


def test_a_preview_result_takes_every_field_and_stays_frozen():
    """PreviewResult (a NamedTuple) must take every field, by position and by name, and the
    result must stay frozen and compare by value."""
    names = list(PreviewResult._fields)
    assert list(inspect.signature(PreviewResult).parameters) == names
    values = (0.01, 0.2, (0.1, 0.2, 0.3), (4, 5, 6), 3, True)
    by_position = PreviewResult(*values)
    by_name = PreviewResult(**dict(zip(names, values, strict=True)))
    assert by_position == by_name and tuple(by_name) == values
    assert hash(by_position) == hash(by_name)
    assert by_name._replace(cg_index=7).cg_index == 7
    with pytest.raises(AttributeError):
        by_name.steering_rad = 0.0  # type: ignore[misc]


def test_preview_lead_is_the_steady_state_sideslip_arm():
    for speed in (5.0, 22.2, 35.0):
        # e_psi_ss = -T' kappa (Rajamani eq. 3.16)
        steady = steady_state_closed_form(CAR, speed, 0.01)
        assert preview_lead_m(CAR, speed) == pytest.approx(-steady.heading_error_rad / 0.01)


def test_on_a_straight_an_offset_to_the_left_steers_right_and_vice_versa():
    path = straight_path()
    gain = preview_gain_rad_per_m(CAR, 16.7, PARAMS)
    left = preview_steering(100.0, 0.8, 0.0, 16.7, path, CAR)
    right = preview_steering(100.0, -0.8, 0.0, 16.7, path, CAR)
    assert left.steering_rad < 0.0 < right.steering_rad
    assert left.point_errors_m == pytest.approx((-0.8, -0.8, -0.8))
    assert left.steering_rad == pytest.approx(-0.8 * sum(PARAMS.weights) * gain)
    assert right.steering_rad == pytest.approx(-left.steering_rad)
    on = preview_steering(100.0, 0.0, 0.0, 16.7, path, CAR)
    assert on.steering_rad == 0.0


def test_on_a_straight_a_heading_to_the_left_steers_right_more_for_far_points():
    path = straight_path()
    result = preview_steering(100.0, 0.0, 0.05, 22.2, path, CAR)
    assert result.steering_rad < 0.0
    errors = result.point_errors_m
    assert errors[0] > errors[1] > errors[2]  # farther points are farther off
    for d, e in zip(PARAMS.distances_m, errors, strict=True):
        assert e == pytest.approx(-d * math.sin(0.05) * math.cos(0.05), rel=1e-9)


def test_the_weights_only_weigh():
    path, _ = circle_path(300.0, True)
    args = (50.0, 300.0 * (1 - math.cos(50.0 / 300.0)), 50.0 / 300.0 - 0.003, 20.0, path, CAR)
    base = preview_steering(*args, PARAMS)
    scaled = preview_steering(*args, PreviewParams(weights=tuple(5 * g for g in PARAMS.weights)))
    assert scaled.steering_rad == pytest.approx(base.steering_rad, rel=1e-12)


def test_the_hint_is_returned_and_gives_the_same_answer():
    path, _ = circle_path(150.0, True)
    x, y, psi = 150.0 * math.sin(0.4), 150.0 * (1 - math.cos(0.4)), 0.4
    cold = preview_steering(x, y, psi, 16.7, path, CAR)
    warm = preview_steering(x, y, psi, 16.7, path, CAR, hint_index=cold.cg_index)
    assert warm == cold
    assert cold.cg_index == path.project(x, y).index
    assert all(i > cold.cg_index for i in cold.reference_indices)


def test_preview_points_past_the_end_of_the_path_are_flagged():
    path = straight_path(100.0)
    assert not preview_steering(50.0, 0.0, 0.0, 16.7, path, CAR).off_end
    assert preview_steering(90.0, 0.0, 0.0, 16.7, path, CAR).off_end


@pytest.mark.parametrize("speed", [3.0, 10.0, 16.7, 22.2, 30.0, 40.0])
def test_default_preview_alone_closes_a_stable_loop_with_one_sample_of_delay(speed):
    # Linearise the actual function on a straight (finite differences in e_y and e_psi), close
    # it around the ZOH model at 20 ms with the command applied one sample late.
    path = straight_path()
    h = 1e-4
    k_ey = (preview_steering(100.0, h, 0.0, speed, path, CAR).steering_rad
            - preview_steering(100.0, -h, 0.0, speed, path, CAR).steering_rad) / (2 * h)
    k_epsi = (preview_steering(100.0, 0.0, h, speed, path, CAR).steering_rad
              - preview_steering(100.0, 0.0, -h, speed, path, CAR).steering_rad) / (2 * h)
    d = discretise(error_model(CAR, speed), 0.02)
    closed = np.zeros((5, 5))
    closed[:4, :4] = d.Ad
    closed[:4, 4] = d.Bd[:, 0]
    closed[4, :4] = [k_ey, 0.0, k_epsi, 0.0]
    assert np.max(np.abs(np.linalg.eigvals(closed))) < 0.999


@pytest.mark.parametrize("speed", [16.7, 22.2])
def test_preview_alone_brings_the_car_back_to_a_straight(speed):
    # The linear error model driven by the preview steering computed from the pose.
    path = straight_path(600.0)
    d = discretise(error_model(CAR, speed), 0.02)
    state = np.array([1.0, 0.0, 0.0, 0.0])
    x_along, hint = 20.0, None
    for _ in range(500):
        result = preview_steering(x_along, state[0], state[2], speed, path, CAR, hint_index=hint)
        hint = result.cg_index
        state = d.Ad @ state + d.Bd[:, 0] * result.steering_rad
        x_along += speed * 0.02
    assert abs(state[0]) < 0.05 and abs(state[2]) < 0.01


def test_preview_points_too_close_for_the_speed_are_refused():
    near = PreviewParams(distance_m=1.0, multipliers=(1.0,), weights=(1.0,))
    assert preview_gain_rad_per_m(CAR, 10.0, near) > 0.0
    with pytest.raises(ValueError, match="not positive"):
        preview_gain_rad_per_m(CAR, 40.0, near)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"distance_m": 0.0}, "distance_m"),
        ({"distance_m": math.nan}, "distance_m"),
        ({"multipliers": (1.0, 2.0)}, "one weight per multiplier"),
        ({"multipliers": (), "weights": ()}, "at least one"),
        ({"multipliers": (1.0, -2.0, 3.0)}, r"multipliers\[1\]"),
        ({"weights": (0.5, math.inf, 0.1)}, r"weights\[1\]"),
        ({"weights": (0.0, 0.0, 0.0)}, "all be zero"),
        ({"window_m": -1.0}, "window_m"),
        ({"weights": [0.5, 0.3, 0.2]}, "tuples"),
    ],
)
def test_preview_params_are_validated(kwargs, field):
    with pytest.raises(ValueError, match=field):
        PreviewParams(**kwargs)


@pytest.mark.parametrize("bad", [0.0, -3.0, math.nan, math.inf])
def test_a_bad_speed_is_refused(bad):
    with pytest.raises(ValueError, match="speed_mps"):
        preview_steering(10.0, 0.0, 0.0, bad, straight_path(), CAR)


def test_a_non_finite_heading_is_refused():
    with pytest.raises(ValueError, match="psi_rad"):
        preview_steering(10.0, 0.0, math.nan, 10.0, straight_path(), CAR)


def test_blend_defaults_sum_to_one_so_steady_cornering_stays_unbiased():
    blend = SteeringBlend()
    assert blend.feedback_weight + blend.preview_weight == pytest.approx(1.0)
    delta_ss = steady_state_closed_form(CAR, 22.2, 1.0 / 250.0).steering_rad
    assert blend_steering(delta_ss, delta_ss) == pytest.approx(delta_ss, rel=1e-15)


def test_blend_is_eq_36():
    blend = SteeringBlend(feedback_weight=0.6, preview_weight=0.5)
    assert blend_steering(0.02, -0.01, blend) == pytest.approx(0.6 * 0.02 - 0.5 * 0.01)


def test_blend_passes_a_non_finite_term_on_for_the_limiter():
    assert math.isnan(blend_steering(math.nan, 0.01))
    assert math.isinf(blend_steering(0.01, math.inf))


@pytest.mark.parametrize("kwargs", [{"feedback_weight": -0.1}, {"preview_weight": math.nan},
                                    {"feedback_weight": 0.0, "preview_weight": 0.0}])
def test_blend_weights_are_validated(kwargs):
    with pytest.raises(ValueError, match="SteeringBlend"):
        SteeringBlend(**kwargs)


def test_a_projection_handed_in_gives_the_same_answer():
    """The node projects each pose once and hands it to the preview as the centre of gravity."""
    path, _ = circle_path(150.0, True)
    x, y, psi = 150.0 * math.sin(0.4) + 0.3, 150.0 * (1 - math.cos(0.4)) - 0.2, 0.41
    own = preview_steering(x, y, psi, 16.7, path, CAR)
    handed = preview_steering(x, y, psi, 16.7, path, CAR, cg=path.project(x, y))
    assert handed == own


def test_hints_found_ahead_give_the_same_answer():
    """The node finds the preview points' starting segments when the pose's position arrives,
    before the heading; handed in, they give what the preview works out by itself."""
    path, _ = circle_path(150.0, True)
    x, y, psi = 150.0 * math.sin(0.4) + 0.3, 150.0 * (1 - math.cos(0.4)) - 0.2, 0.41
    cg = path.project(x, y)
    own = preview_steering(x, y, psi, 16.7, path, CAR)
    handed = preview_steering(x, y, psi, 16.7, path, CAR, cg=cg,
                              hints=preview_hints(path, cg))
    assert handed == own


def test_a_gain_built_once_gives_the_same_answer_and_the_same_refusals():
    """The node builds the PreviewGain of its vehicle and points at start-up and hands it in;
    the preview and the refusal of points too close for the speed are those without it."""
    path, _ = circle_path(150.0, True)
    x, y, psi = 150.0 * math.sin(0.4) + 0.3, 150.0 * (1 - math.cos(0.4)) - 0.2, 0.41
    heavy = VehicleParams(mass_kg=2100.0, cg_to_front_m=1.3)
    gain = PreviewGain.of(heavy, PARAMS)
    assert PreviewGain.of(CAR) == PreviewGain.of(CAR, PARAMS) != gain
    for speed in (3.0, 16.7, 29.9):
        own = preview_steering(x, y, psi, speed, path, heavy)
        handed = preview_steering(x, y, psi, speed, path, heavy, gain=gain)
        assert handed == own and handed.steering_rad == (
            preview_gain_rad_per_m(heavy, speed, PARAMS) * own.deviation_m)
    near = PreviewParams(distance_m=1.0, multipliers=(1.0,), weights=(1.0,))
    with pytest.raises(ValueError, match="not positive"):
        PreviewGain.of(CAR, near).rad_per_m(40.0)
    with pytest.raises(ValueError, match="speed_mps"):
        gain.rad_per_m(math.nan)


@pytest.mark.parametrize("pose", [(math.nan, 0.0, 0.0), (0.0, math.inf, 0.0),
                                  (0.0, 0.0, math.nan)])
def test_a_non_finite_pose_is_refused_even_with_its_projection(pose):
    path, _ = circle_path(150.0, True)
    with pytest.raises(ValueError, match="finite"):
        preview_steering(*pose, 16.7, path, CAR, cg=path.project(1.0, 0.0))
