"""The model cars the tubesteer law's model can be of (controller.law.model_cars): the choice
from the quick fit's K and J, the hysteresis, the bounds, the cars kept and a design that fails."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import controller.law.model_cars as model_cars
from controller.law.actuator_model import ActuatorModel
from controller.law.lookahead_config import LookaheadConfig
from controller.law.model import VehicleParams, with_understeer_gradient
from controller.law.model_cars import KEPT, ModelCar, ModelCars
from controller.law.understeer_estimate import UndersteerConfig, yaw_term_s2

MODEL = VehicleParams()
K0 = MODEL.understeer_gradient_rad_per_mps2
IZ0 = MODEL.yaw_inertia_kgm2
J0 = yaw_term_s2(MODEL)


def _cars(**understeer: float) -> ModelCars:
    return ModelCars(MODEL, ActuatorModel(),
                     LookaheadConfig(understeer=UndersteerConfig(**understeer)))


def test_the_model_cars_move_back_keep_a_few_and_stay_steady_over_the_grid() -> None:
    """Back to the configured car once the fit is within model_beyond of it again; the least
    recently used of the other cars dropped beyond KEPT; a fit beyond any steady state
    (K = -0.05: critical speed 7 m/s) gives a model still steady at the grid's top speed; a
    car whose design fails stays out, the current one kept."""
    cars = _cars()
    step = cars.config.understeer.model_step_rad_per_mps2
    assert cars.target(K0 - 0.001) is None  # within model_beyond: the gain's
    target = cars.target(0.0)
    assert target is not None and target.yaw_inertia_kgm2 == IZ0
    assert target.gradient_rad_per_mps2 == pytest.approx(0.0, abs=step / 2)
    cars.switch(target, 22.2)
    assert cars.vehicle_now.understeer_gradient_rad_per_mps2 == pytest.approx(
        target.gradient_rad_per_mps2)
    assert cars.target(target.gradient_rad_per_mps2 + 0.7 * step) is None  # the hysteresis
    assert cars.target(K0 - 0.0005) == cars.configured_car  # back within model_beyond
    for i in range(1, KEPT + 2):  # a fit creeping back up, still beyond model_beyond
        cars.switch(cars.target(i * step), 22.2)
    assert len(cars.kept) == KEPT and cars.kept[0] == cars.configured_car
    assert target not in cars.kept  # the least recently used went first
    lowest = cars.target(-0.05).gradient_rad_per_mps2
    top = cars.config.grid.max_mps
    assert MODEL.wheelbase_m + lowest * top * top >= MODEL.wheelbase_m / 2 - 1e-9

    current = cars.car
    real = model_cars.LookaheadMpc.design_at

    def failing(self, speed_mps: float) -> None:
        raise np.linalg.LinAlgError("no design")

    bad = ModelCar(current.gradient_rad_per_mps2 - 2 * step, IZ0)
    try:
        model_cars.LookaheadMpc.design_at = failing
        with pytest.raises(np.linalg.LinAlgError):
            cars.switch(bad, 22.2)
    finally:
        model_cars.LookaheadMpc.design_at = real
    assert cars.car == current
    assert cars.target(bad.gradient_rad_per_mps2) is None  # not offered again


def test_the_inertia_follows_the_yaw_term_beyond_the_margin_in_steps_up_to_the_bound() -> None:
    """J within model_inertia_beyond_ratio of the model's keeps the inertia; beyond it the
    inertia is the configured one times the step ratio's nearest power, with a hysteresis of
    0.75 of a step, never above model_inertia_max_ratio times it nor below it; the model car
    has the configured tyres and that inertia."""
    cars = _cars()
    cfg = cars.config.understeer
    ratio, beyond = cfg.model_inertia_step_ratio, cfg.model_inertia_beyond_ratio
    assert cars.target(K0, J0 * beyond * 0.99) is None
    target = cars.target(K0, J0 * 2.3)
    assert target is not None and target.gradient_rad_per_mps2 == K0
    steps = round(math.log(2.3) / math.log(ratio))
    assert target.yaw_inertia_kgm2 == pytest.approx(IZ0 * ratio ** steps)
    cars.switch(target, 22.2)
    assert cars.vehicle_now == dataclasses.replace(MODEL, yaw_inertia_kgm2=target.yaw_inertia_kgm2)
    assert cars.target(K0, J0 * ratio ** (steps + 0.7)) is None  # within the hysteresis
    up = cars.target(K0, J0 * ratio ** (steps + 0.8))
    assert up.yaw_inertia_kgm2 == pytest.approx(IZ0 * ratio ** (steps + 1))
    top = math.floor(math.log(cfg.model_inertia_max_ratio) / math.log(ratio) + 1e-9)
    assert cars.target(K0, J0 * 100.0).yaw_inertia_kgm2 == pytest.approx(IZ0 * ratio ** top)
    assert IZ0 * ratio ** top <= cfg.model_inertia_max_ratio * IZ0
    assert cars.target(K0, J0 * 0.5) == cars.configured_car  # never below the configured
    for absurd in (math.nan, math.inf, 0.0, -J0, 1e308):  # the inertia stays, nothing raises
        assert cars.target(K0, absurd) is None


def test_a_yaw_term_that_the_fitted_tyres_explain_moves_no_inertia() -> None:
    """A neutral car's J is its softer rear tyres' (the fitted K's), not inertia: the model
    softens its tyres and keeps the inertia, whether or not its tyres have moved yet; for a K
    above the configured one (a load, or tyres near their limit) J is set against the configured
    car's J grown in proportion to K."""
    cars = _cars()
    neutral = with_understeer_gradient(MODEL, 0.0)
    assert yaw_term_s2(neutral) > 1.25 * J0  # as much as an inertia 1.6 times the model's
    target = cars.target(0.0, yaw_term_s2(neutral))
    assert target.yaw_inertia_kgm2 == IZ0 and target.gradient_rad_per_mps2 < K0
    cars.switch(target, 22.2)  # its tyres moved: the same fit asks for nothing more
    assert cars.target(0.0, yaw_term_s2(neutral)) is None
    cars = _cars()
    within = _cars(model_beyond_rad_per_mps2=0.01)  # the tyres stay: K within the margin
    assert within.target(0.0, yaw_term_s2(neutral)) is None
    assert cars.target(1.5 * K0, 1.5 * J0 * 1.2) is None
    moved = cars.target(1.5 * K0, 1.5 * J0 * 1.3)
    assert moved == ModelCar(K0, IZ0 * cars.config.understeer.model_inertia_step_ratio)


def test_a_nearly_neutral_configured_car_does_not_grow_j_with_k() -> None:
    """For a configured car within model_beyond of neutral a K read above it says nothing of a
    load: twice its J moves its inertia whatever K's noise (a ratio of two small Ks would
    divide J by anything)."""
    nearly = with_understeer_gradient(MODEL, 1e-4)
    cars = ModelCars(nearly, ActuatorModel(), LookaheadConfig())
    for k in (1e-4, 4e-4, -2e-4):
        moved = cars.target(k, 2.0 * yaw_term_s2(nearly))
        assert moved is not None and moved.yaw_inertia_kgm2 > nearly.yaw_inertia_kgm2


def test_an_inertia_ratio_of_one_keeps_the_configured_inertia() -> None:
    cars = _cars(model_inertia_step_ratio=1.0)
    assert cars.target(K0, J0 * 3.0) is None
    assert cars.target(0.0, J0 * 3.0).yaw_inertia_kgm2 == IZ0


@pytest.mark.parametrize(("name", "value"), [
    ("model_inertia_step_ratio", 1.02), ("model_inertia_step_ratio", 0.0),
    ("model_inertia_step_ratio", math.inf), ("model_inertia_beyond_ratio", 0.9),
    ("model_inertia_beyond_ratio", math.inf), ("model_inertia_max_ratio", 0.5),
    ("model_inertia_max_ratio", math.nan), ("model_inertia_max_ratio", 1.1)])
def test_a_bad_inertia_setting_is_refused_naming_it(name: str, value: float) -> None:
    with pytest.raises(ValueError, match=name):
        UndersteerConfig(**{name: value})


def test_a_car_of_more_than_twice_the_inertia_at_100_kmh_is_tracked() -> None:
    """Table 1's car with a yaw inertia of 3500 kg m^2 (2.3 times the model's) at 100 km/h on
    the lane change of tools.cars_unlike_the_belief: with the model's inertia kept it left the
    path by 0.086 m; with the model's inertia following the fitted J, within 0.065 m (0.052 m
    measured), that inertia within a step of the car's by the end."""
    from hil.harness import RunSpec, run_lockstep
    from hil.report import run_metrics
    from tools.cars_unlike_the_belief import lane_change

    scenario = lane_change("yaw inertia 3500 kg m^2 (K 0.0046)", 100.0)
    data = run_lockstep(scenario, RunSpec(profile="tubesteer"))
    m = run_metrics(data)
    assert m["max_abs_e_y_m"] <= 0.065
    first, last = data.cycles[0], data.cycles[-1]
    assert first.model_yaw_inertia_kgm2 == IZ0
    ratio = UndersteerConfig().model_inertia_step_ratio
    assert 3500.0 / ratio <= last.model_yaw_inertia_kgm2 <= 3500.0 * ratio
    assert last.model_understeer_gradient_rad_per_mps2 == K0  # its tyres are the model's


def test_a_moved_car_builds_its_next_design_after_the_command() -> None:
    """A moved car's designs are built as the speed meets them: observe (after the command)
    builds one at or next to the speed at a time, so that the cycle that gets there finds it."""
    from controller.law.lookahead_steering import LookaheadSteering

    # the estimate off: the car stays where it is put, whatever the fit has not learnt
    config = LookaheadConfig(understeer=UndersteerConfig(enabled=False))
    law = LookaheadSteering(MODEL, ActuatorModel(), config)
    grid = law.config.grid
    v = grid.nearest(22.2)
    law.observe_motion(0.0, v, 0.0, 0.0, 0.0)
    law.cars.switch(ModelCar(K0, IZ0 * 2.0), v)  # as observe does when the fit asks
    assert set(law.mpc.designs) == {v}
    law.observe(0.0, 0.0, False)
    assert set(law.mpc.designs) == {v, v - grid.step_mps}
    law.observe(0.0, 0.0, False)
    assert set(law.mpc.designs) == {v - grid.step_mps, v, v + grid.step_mps}
    law.observe(0.0, 0.0, False)
    assert len(law.mpc.designs) == 3  # both neighbours built: nothing more
    far = v + 3 * grid.step_mps  # a speed whose own design is missing: that one first
    law.observe_motion(0.02, far, 0.0, 0.0, 0.0)
    law.observe(0.0, 0.0, False)
    assert far in law.mpc.designs and len(law.mpc.designs) == 4
    assert len(law.cars.configured.designs) == 0  # the configured car's are the node's
