"""The online understeer estimate and the steering gain the tubesteer law takes from it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.law.actuator_model import ActuatorModel
from controller.law.lookahead_config import LookaheadConfig
from controller.law.lookahead_mpc import LookaheadMpc
from controller.law.model import G_MPS2, VehicleParams
from controller.law.understeer_estimate import (
    UndersteerConfig,
    UndersteerEstimate,
    steering_gain,
    yaw_term_s2,
)

MODEL = VehicleParams()
# a neutral car (CommonRoad's BMW 320i with its normalised stiffness of 20.89 per rad)
NEUTRAL = VehicleParams(mass_kg=1093.3, yaw_inertia_kgm2=1791.6, cg_to_front_m=1.156,
                        cg_to_rear_m=1.422, cornering_stiffness_front_npr=61800.0,
                        cornering_stiffness_rear_npr=50200.0)


def _drive(estimate: UndersteerEstimate, car: VehicleParams, speed_mps: float,
           seconds: float, amplitude_rad: float, offset_rad: float = 0.0,
           seed: int = 3) -> None:
    """The linear single-track car (exact linear tyres) steered by a 0.3 Hz sine, read at
    100 Hz with the emulator's sensor noise; ``offset_rad`` biases the wheel angle sensor."""
    rng = np.random.default_rng(seed)
    m, iz, lf, lr = car.mass_kg, car.yaw_inertia_kgm2, car.cg_to_front_m, car.cg_to_rear_m
    cf, cr = 2 * car.cornering_stiffness_front_npr, 2 * car.cornering_stiffness_rear_npr
    v, dt = speed_mps, 0.001
    beta = r = 0.0
    for i in range(round(seconds / dt)):
        t = i * dt
        delta = amplitude_rad * math.sin(2 * math.pi * 0.3 * t)
        ff = cf * (delta - beta - lf * r / v)
        fr = cr * (-beta + lr * r / v)
        beta += dt * ((ff + fr) / (m * v) - r)
        r += dt * (lf * ff - lr * fr) / iz
        if i % 10 == 0:
            estimate.update(t, v, r + rng.normal(0, 0.003), (ff + fr) / m + rng.normal(0, 0.05),
                            delta + offset_rad + rng.normal(0, 0.0005), 1.0 * G_MPS2)


def test_the_model_gradient_is_the_prior_and_gain_one_before_any_reading() -> None:
    estimate = UndersteerEstimate(UndersteerConfig(), MODEL)
    assert estimate.gradient_rad_per_mps2 == MODEL.understeer_gradient_rad_per_mps2
    assert estimate.gain(22.2) == 1.0


@pytest.mark.parametrize("car", [NEUTRAL, MODEL,
                                 VehicleParams(mass_kg=1900.0, yaw_inertia_kgm2=2800.0)],
                         ids=["neutral", "the model's", "heavy"])
def test_the_fit_recovers_the_cars_gradient_and_yaw_term(car: VehicleParams) -> None:
    estimate = UndersteerEstimate(UndersteerConfig(), MODEL)
    _drive(estimate, car, 22.2, 20.0, math.radians(1.0))
    assert estimate.gradient_rad_per_mps2 == pytest.approx(
        car.understeer_gradient_rad_per_mps2, abs=4e-4)
    assert estimate.yaw_term_s2 == pytest.approx(yaw_term_s2(car), rel=0.2)


def test_a_sensor_offset_is_fitted_apart_from_the_gradient() -> None:
    estimate = UndersteerEstimate(UndersteerConfig(), MODEL)
    _drive(estimate, NEUTRAL, 22.2, 20.0, math.radians(1.0), offset_rad=math.radians(0.5))
    assert estimate.gradient_rad_per_mps2 == pytest.approx(0.0, abs=3e-4)
    assert estimate.offset_rad == pytest.approx(math.radians(0.5), abs=math.radians(0.05))


def test_the_gain_makes_the_neutral_car_answer_as_the_model() -> None:
    """At 80 km/h the neutral car turns 1.9 times as much per angle: its wheel angle per model
    angle is about 0.53, and the steady yaw rates then agree."""
    estimate = UndersteerEstimate(UndersteerConfig(), MODEL)
    _drive(estimate, NEUTRAL, 22.2, 20.0, math.radians(1.0))
    v = 22.2
    c = estimate.gain(v)
    assert c == pytest.approx(0.53, abs=0.03)
    yaw_per_angle = lambda car: v / (car.wheelbase_m + car.understeer_gradient_rad_per_mps2  # noqa: E731
                                     * v * v)
    assert c * yaw_per_angle(NEUTRAL) == pytest.approx(yaw_per_angle(MODEL), rel=0.05)


def test_readings_beyond_the_friction_use_and_below_the_speed_are_not_taken() -> None:
    estimate = UndersteerEstimate(UndersteerConfig(max_friction_use=0.6, min_speed_mps=5.0),
                                  MODEL)
    t = 0.0
    for _ in range(500):  # saturated: a slip difference of 0.1 rad at 0.9 of the friction
        t += 0.01
        estimate.update(t, 20.0, 0.4, 0.9 * 8.0, 0.1 + 2.578 * 0.4 / 20.0, 8.0)
    for _ in range(500):  # too slow
        t += 0.01
        estimate.update(t, 3.0, 0.4, 2.0, 0.2, 8.0)
    assert estimate.gradient_rad_per_mps2 == pytest.approx(
        MODEL.understeer_gradient_rad_per_mps2, rel=1e-6)


def test_a_non_finite_reading_changes_nothing() -> None:
    estimate = UndersteerEstimate(UndersteerConfig(), MODEL)
    for i, bad in enumerate([math.nan, math.inf]):
        estimate.update(0.01 * i, 20.0, bad, 2.0, 0.01, 9.0)
        estimate.update(0.01 * i, 20.0, 0.1, 2.0, bad, 9.0)
    assert estimate.gradient_rad_per_mps2 == MODEL.understeer_gradient_rad_per_mps2


def test_the_gain_is_kept_within_its_bounds_and_one_when_disabled() -> None:
    # a car beyond its critical speed (K < 0, L + K v^2 < 0) has no positive gain
    assert steering_gain(2.578, 0.0046, -0.01, 30.0) < 0.0
    estimate = UndersteerEstimate(UndersteerConfig(gain_min=0.25), MODEL)
    estimate._theta[0] = -0.01
    assert estimate.gain(30.0) == 0.25
    off = UndersteerEstimate(UndersteerConfig(enabled=False), MODEL)
    _drive(off, NEUTRAL, 22.2, 5.0, math.radians(1.0))
    assert off.gain(22.2) == 1.0


@pytest.mark.parametrize(("values", "field"), [
    ({"max_friction_use": 1.0}, "max_friction_use"),
    ({"gain_min": 1.5}, "gain_min"),
    ({"gain_max": 0.9}, "gain_max"),
    ({"time_constant_s": 0.0}, "time_constant_s"),
    ({"enabled": 1}, "enabled"),
])
def test_a_bad_config_is_refused_naming_the_field(values: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        UndersteerConfig(**values)


def test_the_qp_keeps_the_cars_angle_and_rate_under_a_gain() -> None:
    """The QP's variables are model angles: with c = 0.5 they may be twice the car's, with
    c = 2 half; its angle bounds are 25 deg / c and its rate rows 15 deg/s T / c around the
    last command (in model units), so that the plan times c keeps both as the car's."""
    mpc = LookaheadMpc(VehicleParams(), ActuatorModel(), LookaheadConfig())
    cfg = mpc.config
    step = cfg.steering_rate_max_radps * cfg.sample_time_s
    limit = cfg.steering_angle_max_rad
    r = 15.0 * np.full(cfg.horizon + 1, 0.05)  # a demand far beyond the limits
    design = mpc.design_at(15.0)
    nv = design.blocks.shape[1]
    backend = mpc._backend(design)
    seen = {}
    real_solve = backend.solve

    def spy(f, lower, upper, start):
        seen["lower"], seen["upper"] = lower.copy(), upper.copy()
        return real_solve(f, lower, upper, start)

    backend.solve = spy
    for gain in (0.5, 2.0):
        mpc.reset()
        last = math.radians(10.0) / gain  # the car's 10 deg, as a model angle
        result = mpc.solve(np.array([-2.0, 0.0, -0.2, 0.0, last]), r, 0.0, last, 15.0, None,
                           gain)
        np.testing.assert_allclose(seen["upper"][:nv], limit / gain, rtol=1e-12)
        np.testing.assert_allclose(seen["lower"][:nv], -limit / gain, rtol=1e-12)
        rate = slice(nv + 1, 2 * nv + 1)
        assert seen["upper"][rate][0] == pytest.approx(last + step / gain)
        assert seen["lower"][rate][0] == pytest.approx(last - step / gain)
        np.testing.assert_allclose(seen["upper"][rate][1:], step / gain, rtol=1e-12)
        car = gain * np.concatenate([[last], result.nominal_inputs])
        assert np.max(np.abs(np.diff(car))) <= step + 1e-7
        assert np.max(np.abs(car)) <= limit + 1e-9


def _escort_lane_change():
    """The paper's 80 km/h lane change on mu 0.9, driven by the neutral Ford Escort of
    tools.cars_unlike_the_belief (the controller believing Table 1's car)."""
    from hil.scenario import load_scenario, with_values
    from tools.cars_unlike_the_belief import CARS

    car = CARS["CommonRoad Ford Escort (K 0)"]
    return with_values(load_scenario("paper_80kph_mu06_nominal"), {
        "road.friction": 0.9, "road.bank_tan": 0.0,
        **{f"vehicle.{key}": value for key, value in car.items()}})


def test_a_neutral_car_at_80_kmh_is_tracked() -> None:
    """A neutral car (K = 0, the model's 0.0046) on the 80 km/h lane change on mu 0.9: with the
    model's gain the loop oscillated and left the path by 3.5 m; with the gain estimated,
    within 0.6 m (lockstep, deterministic)."""
    from hil.harness import RunSpec, run_lockstep
    from hil.report import run_metrics

    m = run_metrics(run_lockstep(_escort_lane_change(), RunSpec(profile="tubesteer")))
    assert m["max_abs_e_y_m"] <= 0.6
    assert m["max_abs_command_rate_degps"] <= 15.0 + 1e-9


def test_the_tyre_fit_starts_over_once_the_gradient_has_moved() -> None:
    """What the tyre fit took up of the model's old gain is the gain's once the estimate has
    moved: the fit is back at its prior then, and not before."""
    from controller.law.lookahead_steering import LookaheadSteering
    from controller.law.path import ReferencePath

    law = LookaheadSteering(MODEL, ActuatorModel(), LookaheadConfig())
    x = np.linspace(0.0, 400.0, 801)
    path = ReferencePath.from_points(x, np.zeros_like(x))
    z = np.zeros(4)

    def cycle(t: float) -> None:
        law.step(t, z, 0.0, 0.0, t, 22.2, path, 50.0, 0.0)

    for i in range(300):  # a tyre fit well away from its prior
        law.tyres.update(3.0 * math.sin(0.05 * i), 1.5 * math.sin(0.05 * i), 0.02)
    fitted = law.tyres.stiffness_scale
    assert fitted != 1.0
    cycle(0.0)
    assert law.tyres.stiffness_scale == pytest.approx(fitted, rel=0.05)  # not moved: kept
    _drive(law.understeer, NEUTRAL, 22.2, 20.0, math.radians(1.0))  # K from 0.0046 to 0
    cycle(0.02)  # one cycle on: the fit's forgetting alone would keep it where it was
    assert law.tyres.stiffness_scale == 1.0


def test_no_gain_without_a_steady_model_and_no_nan_from_absurd_readings() -> None:
    """A model beyond its own critical speed has no steady gain to compare with: gain 1. A
    reading beyond every DBC range (finite, absurd) leaves a finite estimate."""
    oversteering = VehicleParams(cornering_stiffness_front_npr=110000.0,
                                 cornering_stiffness_rear_npr=30000.0)
    assert oversteering.understeer_gradient_rad_per_mps2 < 0.0
    critical = math.sqrt(-oversteering.wheelbase_m
                         / oversteering.understeer_gradient_rad_per_mps2)
    estimate = UndersteerEstimate(UndersteerConfig(), oversteering)
    assert math.isnan(steering_gain(oversteering.wheelbase_m,
                                    oversteering.understeer_gradient_rad_per_mps2, 0.0,
                                    critical))
    assert estimate.gain(critical) == 1.0
    estimate = UndersteerEstimate(UndersteerConfig(), MODEL)
    for i in range(5):
        estimate.update(0.01 * i, 20.0, 1e200, 2.0, 1e200, 9.0)
    assert math.isfinite(estimate.gradient_rad_per_mps2)
    assert math.isfinite(estimate.gain(1e200))


def test_the_gradient_is_learnt_in_the_shadow_of_a_driver() -> None:
    """A node that never steers (shadow mode, the emulated driver on the lane change) learns
    the neutral Ford Escort's gradient from the driver's steering all the same, so it engages
    with the car's gain."""
    from hil.harness import RunSpec, run_lockstep

    data = run_lockstep(_escort_lane_change(), RunSpec(profile="tubesteer", shadow=True))
    assert not any(c.enabled for c in data.cycles)
    learnt = [c.understeer_gradient_rad_per_mps2 for c in data.cycles]
    assert learnt[0] == pytest.approx(MODEL.understeer_gradient_rad_per_mps2)
    assert abs(learnt[-1]) < 0.001  # the Escort's K is 0; the model's 0.0046
