"""The online understeer estimate and the steering gain the tubesteer law takes from it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from controller.law.actuator_model import ActuatorModel
from controller.law.lookahead_config import LookaheadConfig
from controller.law.lookahead_mpc import LookaheadMpc
from controller.law.model import G_MPS2, VehicleParams, with_understeer_gradient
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
    model's gain the loop oscillated and left the path by 3.5 m; with the gain estimated and
    the model's car following it, within 0.15 m (0.07 m measured; lockstep, deterministic)."""
    from hil.harness import RunSpec, run_lockstep
    from hil.report import run_metrics

    m = run_metrics(run_lockstep(_escort_lane_change(), RunSpec(profile="tubesteer")))
    assert m["max_abs_e_y_m"] <= 0.15
    assert m["max_abs_command_rate_degps"] <= 15.0 + 1e-9


def test_a_neutral_car_at_100_kmh_is_tracked() -> None:
    """The neutral BMW 320i at 100 km/h on the lane change of tools.cars_unlike_the_belief:
    the steady gain alone left its yaw dynamics the model's and the loop left the path by
    5 m; with the model's car following the estimate, within 0.15 m (0.06 m measured)."""
    from hil.harness import RunSpec, run_lockstep
    from hil.report import run_metrics
    from tools.cars_unlike_the_belief import lane_change

    data = run_lockstep(lane_change("CommonRoad BMW 320i (K 0)", 100.0),
                        RunSpec(profile="tubesteer"))
    m = run_metrics(data)
    assert m["max_abs_e_y_m"] <= 0.15
    assert m["max_abs_command_rate_degps"] <= 15.0 + 1e-9
    # the record says which car the model was of: the configured one first, then (the
    # estimate near the BMW's 0) one within a step and its hysteresis of the estimate
    first, last = data.cycles[0], data.cycles[-1]
    assert first.model_understeer_gradient_rad_per_mps2 == pytest.approx(
        MODEL.understeer_gradient_rad_per_mps2)
    assert abs(last.model_understeer_gradient_rad_per_mps2
               - last.understeer_gradient_rad_per_mps2) <= 0.75 * 0.0005 + 1e-12
    assert abs(last.understeer_gradient_rad_per_mps2) < 5e-4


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


def test_the_quick_fits_gate_judges_readings_against_the_friction_the_car_has_used() -> None:
    """A model that answers sooner than the car makes the tyre fit read a road of ice; the
    accelerometer's reading bounds the friction the understeer fits' gates use from below."""
    from controller.law.lookahead_steering import LookaheadSteering

    law = LookaheadSteering(MODEL, ActuatorModel(), LookaheadConfig())
    for _ in range(100):  # the linear model's 5 m/s^2 against the tyres' 1
        law.tyres.update(5.0, -4.0, 0.02)
    assert law.tyres.friction < 0.2
    law.observe_motion(0.0, 22.2, -4.0 / 22.2, -4.0, math.radians(1.0))
    assert law.tyres.friction == pytest.approx(4.0 / G_MPS2)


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
    # and the model's car has moved to it: the controller engages with the car's dynamics
    assert abs(data.cycles[-1].model_understeer_gradient_rad_per_mps2) < 0.001


@pytest.mark.parametrize("gradient", [-0.01, -0.002, 0.0, 0.002,
                                      MODEL.understeer_gradient_rad_per_mps2, 0.0086, 0.03])
def test_a_model_car_is_made_to_any_gradient_by_softening_one_axle(gradient: float) -> None:
    """The rear tyres are softened for less understeer than the configured car's, the front
    ones for more; mass, inertia and geometry stay, and no stiffness grows."""
    car = with_understeer_gradient(MODEL, gradient)
    assert car.understeer_gradient_rad_per_mps2 == pytest.approx(gradient, abs=1e-12)
    assert (car.mass_kg, car.yaw_inertia_kgm2, car.cg_to_front_m, car.cg_to_rear_m) == (
        MODEL.mass_kg, MODEL.yaw_inertia_kgm2, MODEL.cg_to_front_m, MODEL.cg_to_rear_m)
    front, rear = car.cornering_stiffness_front_npr, car.cornering_stiffness_rear_npr
    if gradient < MODEL.understeer_gradient_rad_per_mps2:
        assert front == MODEL.cornering_stiffness_front_npr
        assert 0.0 < rear < MODEL.cornering_stiffness_rear_npr
    elif gradient > MODEL.understeer_gradient_rad_per_mps2:
        assert rear == MODEL.cornering_stiffness_rear_npr
        assert 0.0 < front < MODEL.cornering_stiffness_front_npr
    else:
        assert car == MODEL
    with pytest.raises(ValueError, match="gradient"):
        with_understeer_gradient(MODEL, math.nan)


def _learnt(law, car: VehicleParams, speed_mps: float = 22.2) -> None:
    """``law``'s two fits (the gain's and the quicker one its model's car follows) driven by
    ``car`` as in :func:`_drive`, then one reading through the law (which moves its model's
    car)."""
    for estimate in (law.understeer, law.model_understeer):
        _drive(estimate, car, speed_mps, 20.0, math.radians(1.0))
    law.observe_motion(20.0, speed_mps, 0.0, 0.0, 0.0)
    law.observe(0.0, 20.0, False)  # after the cycle's command: the car moves here


def test_the_model_car_follows_the_estimate_towards_less_understeer() -> None:
    """Learnt on the neutral car, the law's model is a car of the estimate's K within the
    switch's hysteresis (its rear tyres softened), the gain from it to the car then close to
    1, and the last plan goes along as the car's wheel angles (its inertia the configured
    one: the neutral car's yaw term is its softer rear tyres'); a heavier, more understeering
    car keeps the configured tyres (the gain alone answers its K), its inertia raised to what
    its load does not explain of its yaw term; with steps of 0 and an inertia ratio of 1 the
    model never moves."""
    from controller.law.lookahead_steering import LookaheadSteering

    law = LookaheadSteering(MODEL, ActuatorModel(), LookaheadConfig())
    assert law.model_vehicle == MODEL
    law.mpc.adopt_plan(np.full(law.config.horizon, 0.01))
    _learnt(law, NEUTRAL)
    step = law.config.understeer.model_step_rad_per_mps2
    learnt = law.model_understeer.gradient_rad_per_mps2
    assert abs(learnt) < 4e-4
    model = law.model_vehicle
    assert abs(model.understeer_gradient_rad_per_mps2 - learnt) <= 0.75 * step + 1e-12
    assert model.cornering_stiffness_rear_npr < MODEL.cornering_stiffness_rear_npr
    assert model.yaw_inertia_kgm2 == MODEL.yaw_inertia_kgm2
    assert law.model_wheel_angle(22.2, 0.01) == pytest.approx(0.01, rel=0.05)
    carried = law.mpc.plan
    assert carried is not None
    # the plan's angles as the car's are kept: the old model's times its gain (the steady
    # fit's, 0.53 once learnt), the new model's times its own (the quick fit's, about 1)
    new_gain = law.model_understeer.gain(22.2, model.understeer_gradient_rad_per_mps2)
    assert law.understeer_gradient_rad_per_mps2 == learnt  # the gain's fit now
    np.testing.assert_allclose(carried * new_gain, 0.01 * law.understeer.gain(22.2),
                               rtol=1e-9)

    heavy = VehicleParams(mass_kg=1900.0, yaw_inertia_kgm2=2800.0)
    law = LookaheadSteering(MODEL, ActuatorModel(), LookaheadConfig())
    _learnt(law, heavy)
    assert law.understeer.gradient_rad_per_mps2 > MODEL.understeer_gradient_rad_per_mps2 + 1e-3
    model = law.model_vehicle
    assert dataclasses.replace(model, yaw_inertia_kgm2=MODEL.yaw_inertia_kgm2) == MODEL
    # its J, less what its load explains (J grown as K is), in the model's inertia
    ratio = law.config.understeer.model_inertia_step_ratio
    grown = (yaw_term_s2(heavy) / yaw_term_s2(MODEL)) / (
        heavy.understeer_gradient_rad_per_mps2 / MODEL.understeer_gradient_rad_per_mps2)
    assert grown > 1.3
    expected = MODEL.yaw_inertia_kgm2 * grown
    assert expected / ratio <= model.yaw_inertia_kgm2 <= expected * ratio
    # a lighter load understeers less in proportion: within the config's
    # model_beyond_rad_per_mps2 of the model's K the model stays; softer rear tyres beyond it
    # move the model
    beyond = LookaheadConfig().understeer.model_beyond_rad_per_mps2
    k_model = MODEL.understeer_gradient_rad_per_mps2
    light = VehicleParams(mass_kg=MODEL.mass_kg * (1.0 - 0.5 * beyond / k_model))
    softer = with_understeer_gradient(MODEL, k_model - 1.5 * beyond)
    for car, moves in ((light, False), (softer, True)):
        law = LookaheadSteering(MODEL, ActuatorModel(), LookaheadConfig())
        _learnt(law, car)
        assert law.model_understeer.gradient_rad_per_mps2 == pytest.approx(
            car.understeer_gradient_rad_per_mps2, abs=4e-4)
        assert (law.model_vehicle != MODEL) is moves

    fixed = LookaheadConfig(understeer=UndersteerConfig(model_step_rad_per_mps2=0.0,
                                                        model_inertia_step_ratio=1.0))
    law = LookaheadSteering(MODEL, ActuatorModel(), fixed)
    _learnt(law, NEUTRAL)
    assert law.model_vehicle == MODEL
    assert law.understeer.gain(22.2) == pytest.approx(0.53, abs=0.03)


@pytest.mark.parametrize("name", ["model_step_rad_per_mps2", "model_beyond_rad_per_mps2"])
def test_the_model_cars_steps_take_zero_and_refuse_less(name: str) -> None:
    with pytest.raises(ValueError, match=name):
        UndersteerConfig(**{name: -0.001})
    assert getattr(UndersteerConfig(**{name: 0.0}), name) == 0.0


def test_a_model_step_too_small_to_be_a_car_is_refused() -> None:
    """Each step is a car with its own designs: a step of 1e-9 would build one every frame."""
    with pytest.raises(ValueError, match="model_step_rad_per_mps2"):
        UndersteerConfig(model_step_rad_per_mps2=1e-9)
    assert UndersteerConfig(model_step_rad_per_mps2=1e-4).model_step_rad_per_mps2 == 1e-4


def test_readings_the_filter_carries_from_beyond_the_friction_use_are_not_taken() -> None:
    """A reading beyond max_friction_use at either axle (the yaw acceleration's share of the
    axle forces included) is not taken, nor those of the next filter period (1 /
    filter_bandwidth_hz: the filtered signals still carry it); then readings are taken
    again."""
    cfg = UndersteerConfig()
    friction = 1.0 * G_MPS2
    bandwidth = cfg.model_filter_bandwidth_hz  # the quick fit's (the steady one holds 2 s)
    hold = 1.0 / bandwidth

    def moved(estimate: UndersteerEstimate) -> bool:
        return estimate.gradient_rad_per_mps2 != MODEL.understeer_gradient_rad_per_mps2

    # saturated at 0.9 of the friction for 1 s, then a moderate reading every 10 ms
    estimate = UndersteerEstimate(cfg, MODEL, bandwidth, saturation_hold=True)
    t = 0.0
    for _ in range(100):
        t += 0.01
        estimate.update(t, 20.0, 0.4, 0.9 * friction, 0.1, friction)
    end_of_saturation = t
    while t < end_of_saturation + hold - 0.02:
        t += 0.01
        estimate.update(t, 20.0, 0.1, 1.0, 0.02, friction)
        assert not moved(estimate)
    for _ in range(10):
        t += 0.01
        estimate.update(t, 20.0, 0.1, 1.0, 0.02, friction)
    assert moved(estimate)

    # a moderate acceleration (0.3 of the friction) in a yaw acceleration of 8 rad/s^2: once the
    # filter has the yaw acceleration (0.3 s), the front axle's share is beyond 0.6 of its
    # friction and a new slip difference moves nothing (but the forgetting); without the yaw
    # acceleration it is taken
    def change(yaw_acceleration: float) -> float:
        estimate = UndersteerEstimate(cfg, MODEL, bandwidth, saturation_hold=True)
        for i in range(60):
            r = yaw_acceleration * 0.01 * i
            slip = 0.05 if i < 30 else 0.09
            estimate.update(0.01 * i, 20.0, r, 0.3 * friction, slip + 2.578 * r / 20.0,
                            friction)
            if i == 30:
                before = estimate.gradient_rad_per_mps2
        return abs(estimate.gradient_rad_per_mps2 - before)

    assert change(8.0) < 1e-5
    assert change(0.0) > 1e-4
