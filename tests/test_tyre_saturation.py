"""The tyre forecast of the tubesteer MPC: the brush tyre's inverse, the fit, the forecast."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.law.model import G_MPS2
from controller.law.tyre_saturation import (
    TyreFit,
    TyreSaturationConfig,
    axle_forecast,
    forecast_mps2,
    linear_equivalent_mps2,
    shortfall_mps2,
)
from plant_emulator.tyre import fiala_lateral_force_n


@pytest.mark.parametrize("friction", [0.3, 0.6, 1.0])
@pytest.mark.parametrize("use", [0.05, 0.4, 0.65, 0.9])
def test_linear_equivalent_inverts_the_plants_brush_tyre(friction: float, use: float) -> None:
    """An axle at ``use`` of its friction: the linear tyre at the same slip gives a_lin."""
    stiffness, load = 120000.0, 8000.0  # N/rad, N: any axle, the relation is per unit load
    limit = friction * load
    # the slip at which the brush tyre gives use * mu Fz
    lo, hi = 0.0, math.atan(3.0 * limit / stiffness)
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if fiala_lateral_force_n(mid, stiffness, limit) < use * limit \
            else (lo, mid)
    slip = (lo + hi) / 2
    # accelerations per unit mass of the load's share: a = F / (Fz / g)
    actual = fiala_lateral_force_n(slip, stiffness, limit) * G_MPS2 / load
    linear = stiffness * math.tan(slip) * G_MPS2 / load
    assert linear_equivalent_mps2(np.array([actual]), friction * G_MPS2)[0] \
        == pytest.approx(linear, rel=1e-6)
    assert shortfall_mps2(np.array([-actual]), friction * G_MPS2)[0] \
        == pytest.approx(linear - actual, rel=1e-6)


def test_shortfall_is_small_far_from_the_limit_and_odd() -> None:
    a = np.array([-3.0, -0.1, 0.0, 0.1, 3.0])
    short = shortfall_mps2(a, 0.6 * G_MPS2)
    assert np.allclose(short, -short[::-1])
    assert abs(short[3]) < 1e-3 * 0.1 * 10
    assert short[4] < -0.5  # half the friction: about a fifth of the linear model's force


def _drive(fit: TyreFit, scale: float, friction: float, seconds: float = 6.0) -> None:
    """Curves that sweep the lateral acceleration 0..80 % of the friction, the filter's d the
    exact brush tyre's (scaled) shortfall."""
    mu_g = friction * G_MPS2
    for i in range(round(seconds / 0.02)):
        a = 0.8 * mu_g * math.sin(2 * math.pi * i * 0.02 / 2.0)
        linear = float(linear_equivalent_mps2(np.array([a]), mu_g)[0]) / scale
        fit.update(linear, a - linear, 0.02)


@pytest.mark.parametrize(("scale", "friction"), [(1.0, 0.6), (1.0, 0.4), (1.28, 0.6),
                                                 (0.85, 1.0)])
def test_fit_reads_the_friction_and_tells_a_stiffness_error_from_it(scale: float,
                                                                    friction: float) -> None:
    fit = TyreFit(TyreSaturationConfig())
    _drive(fit, scale, friction)
    assert fit.stiffness_scale == pytest.approx(scale, rel=0.05)
    assert fit.friction == pytest.approx(friction, rel=0.08)


def test_fit_keeps_the_prior_without_excitation_and_on_bad_numbers() -> None:
    cfg = TyreSaturationConfig(friction_prior=0.9)
    fit = TyreFit(cfg)
    for _ in range(500):  # straight road: |a_lin| below the reading threshold
        fit.update(0.3, -0.01, 0.02)
    fit.update(math.nan, 0.0, 0.02)
    fit.update(3.0, math.inf, 0.02)
    assert fit.friction == pytest.approx(0.9, rel=1e-6)
    assert fit.stiffness_scale == pytest.approx(1.0, rel=1e-6)


def test_fit_forgets_towards_the_prior() -> None:
    fit = TyreFit(TyreSaturationConfig(time_constant_s=1.0))
    _drive(fit, 1.0, 0.4)
    low = fit.friction
    for _ in range(500):  # 10 s of straight road
        fit.update(0.0, 0.0, 0.02)
    assert low < 0.5 and fit.friction > 0.9


def _lagging_car(fit: TyreFit, seconds: float, delivered_mps2: float | None) -> None:
    """A model that answers sooner than the car: the linear model's 5 m/s^2 against the
    tyres' 1 m/s^2 (d the difference, read as saturation), the car's |lateral acceleration|
    ``delivered_mps2`` (None: no readings) a moment before."""
    for i in range(round(seconds / 0.02)):
        if delivered_mps2 is not None:
            a = delivered_mps2 if i == 0 else 0.5
            fit.delivered(i * 0.02, -a, -a)
        fit.update(5.0, -4.0, 0.02)


def test_friction_is_never_below_what_the_tyres_have_just_delivered() -> None:
    without = TyreFit(TyreSaturationConfig())
    _lagging_car(without, 1.0, None)
    assert without.friction < 0.2  # the fit alone reads the lag as a road of ice
    fit = TyreFit(TyreSaturationConfig())
    _lagging_car(fit, 1.0, 6.0)
    # 6 m/s^2 a second ago, forgotten with the fit's 3 s
    bound = 6.0 * math.exp(-(1.0 - 0.02) / 3.0) / G_MPS2
    assert fit.friction == pytest.approx(bound, rel=1e-3)
    fit.reset()  # the car read against another model: the road stays
    _lagging_car(fit, 1.0, None)
    assert fit.friction == pytest.approx(bound, rel=1e-3)
    for bad in (math.nan, math.inf):  # no reading: nothing changes
        fit.delivered(1.0, bad, 3.0)
        fit.delivered(1.0, 3.0, bad)
        assert fit.friction == pytest.approx(bound, rel=1e-3)
    # one sensor's glitch alone does not raise the bound: both must show it
    fit.delivered(1.0, -29.0, 2.0)
    fit.delivered(1.0, 2.0, 29.0)
    assert fit.friction == pytest.approx(6.0 * math.exp(-1.0 / 3.0) / G_MPS2, rel=1e-3)
    fit.delivered(1.0, -20.0, -20.0)  # beyond the range: the range's top
    assert fit.friction == pytest.approx(1.2)


def test_what_the_tyres_delivered_is_forgotten_with_the_fits_time_constant() -> None:
    fit = TyreFit(TyreSaturationConfig(time_constant_s=1.0))
    _drive(fit, 1.0, 0.4)
    fit.delivered(0.0, 0.8 * G_MPS2, 0.8 * G_MPS2)  # a road of 0.8 just now
    assert fit.friction == pytest.approx(0.8)
    mu_g = 0.4 * G_MPS2
    for i in range(1, 251):  # 5 s more of the 0.4 road's curves, the car showing 1 m/s^2
        fit.delivered(i * 0.02, 1.0, 1.0)
        a = 0.8 * mu_g * math.sin(2 * math.pi * i * 0.02 / 2.0)
        linear = float(linear_equivalent_mps2(np.array([a]), mu_g)[0])
        fit.update(linear, a - linear, 0.02)
    assert fit.friction == pytest.approx(0.4, rel=0.08)  # the fit's again


def test_forecast_is_the_change_of_the_shortfall_along_the_horizon() -> None:
    fit = TyreFit(TyreSaturationConfig(friction_prior=0.6))
    demand = np.array([0.0, 1.0, 2.0, 3.0, 3.0])
    d = forecast_mps2(0.2, demand, fit)
    assert d[0] == pytest.approx(0.2)
    expected = 0.2 + shortfall_mps2(demand, 0.6 * G_MPS2)
    assert np.allclose(d, expected)
    # a steady demand: the filter's d at every stage
    steady = forecast_mps2(-0.7, np.full(5, 3.0), fit)
    assert np.allclose(steady, -0.7)


CAR = (1412.0, 1523.0, 1.016, 1.562)  # Table 1's: mass, yaw inertia, CG to front, to rear


@pytest.mark.parametrize(("slip_front", "slip_rear"),
                         [(0.02, 0.015), (0.035, 0.01), (0.01, 0.017), (-0.04, -0.012)])
def test_each_axle_s_shortfall_is_the_plant_s_brush_tyre_s(slip_front: float,
                                                          slip_rear: float) -> None:
    """Both axles of the plant's brush tyres on mu 0.6 at a slip each (turning in: the front
    further than steady cornering asks, or the rear), each below 0.8 of its friction where the
    forecast splits in full: what they deliver, as the car's lateral and yaw acceleration,
    against what their linear tyres would at the same slips; the forecast given the delivered
    ones finds the difference, lateral and yaw."""
    mass, inertia, lf, lr = CAR
    mu, stiff_f, stiff_r = 0.6, 120000.0, 220000.0
    wheelbase = lf + lr
    load_f, load_r = mass * G_MPS2 * lr / wheelbase, mass * G_MPS2 * lf / wheelbase
    force_f = fiala_lateral_force_n(slip_front, stiff_f, mu * load_f)
    force_r = fiala_lateral_force_n(slip_rear, stiff_r, mu * load_r)
    lin_f, lin_r = stiff_f * math.tan(slip_front), stiff_r * math.tan(slip_rear)
    a, yaw_acc = (force_f + force_r) / mass, (lf * force_f - lr * force_r) / inertia
    a_lin, yaw_lin = (lin_f + lin_r) / mass, (lf * lin_f - lr * lin_r) / inertia
    fit = TyreFit(TyreSaturationConfig(friction_prior=mu))
    # stage 0 on the straight (no shortfall there), stage 1 at the axles' slips
    d, m = axle_forecast(0.0, np.array([0.0, a]), np.array([0.0, yaw_acc]), fit, *CAR)
    assert d[1] == pytest.approx(a - a_lin, rel=1e-6, abs=1e-9)
    assert m[1] == pytest.approx(yaw_acc - yaw_lin, rel=1e-6, abs=1e-9)


def test_in_steady_cornering_the_axles_forecast_no_yaw_and_the_lumped_shortfall() -> None:
    fit = TyreFit(TyreSaturationConfig(friction_prior=0.6))
    demand = np.array([0.0, 1.0, 2.0, 3.0, 3.0])
    d, m = axle_forecast(0.2, demand, np.zeros(5), fit, *CAR)
    np.testing.assert_allclose(d, forecast_mps2(0.2, demand, fit))
    np.testing.assert_allclose(m, 0.0, atol=1e-12)
    # turning in at 3 m/s^2 the front axle saturates first: the car yaws less than the linear
    # tyres promise, by more the nearer the friction
    _, turning = axle_forecast(0.0, np.array([3.0, 3.0]), np.array([0.3, 0.3]), fit, *CAR)
    _, gentle = axle_forecast(0.0, np.array([1.0, 1.0]), np.array([0.3, 0.3]), fit, *CAR)
    assert turning[1] < gentle[1] < 0.0


def test_an_axle_asked_for_more_than_its_tyres_have_forecasts_the_edge_and_no_yaw() -> None:
    """A lateral step of the path asks the front axle for several g of yaw: that stage gets
    the lumped forecast's edge and no yaw shortfall (the edge's linear equivalent would say the
    car cannot yaw at all), its neighbours within the friction their axles' own."""
    fit = TyreFit(TyreSaturationConfig(friction_prior=1.0))
    demand = np.array([0.0, 2.0, 30.0, 2.0])
    yaw_acc = np.array([0.0, 0.5, 40.0, -0.5])
    d, m = axle_forecast(0.0, demand, yaw_acc, fit, *CAR)
    lumped = forecast_mps2(0.0, demand, fit)
    assert m[2] == 0.0 and d[2] == pytest.approx(lumped[2])
    assert m[1] < 0.0 < m[3]  # turning in, the front short; turning out, the rear
    assert np.all(np.abs(m) < 1.0)


def test_the_axles_forecast_is_continuous_into_the_friction_edge() -> None:
    """Turning in harder and harder at 0.4 g on mu 0.6 until the front axle passes the edge:
    the forecast moves in small steps all the way (it fades into the lumped one and no yaw,
    reached at the edge, rather than jumping there), its yaw share largest short of the edge."""
    fit = TyreFit(TyreSaturationConfig(friction_prior=0.6))
    yaw_acc = np.linspace(0.0, 4.0, 401)
    demand = np.full(yaw_acc.size, 4.0)
    d, m = axle_forecast(0.0, np.concatenate(([0.0], demand)),
                         np.concatenate(([0.0], yaw_acc)), fit, *CAR)
    assert np.max(np.abs(np.diff(d[1:]))) < 0.1 and np.max(np.abs(np.diff(m[1:]))) < 0.15
    assert m[-1] == 0.0 and d[-1] == pytest.approx(forecast_mps2(0.0, [0.0, 4.0], fit)[1])
    assert m[1:].min() < -0.5


def test_forecast_of_a_road_asking_more_than_the_tyres_have_is_the_friction_edge_s() -> None:
    """A 1 m lateral step over 5 m asks up to 14 g: the tyres give at most mu g, so the forecast
    there is the shortfall at the forecast's edge of the friction, of the demand's sign, and
    not a - a_lin of the demand (which grows with it and changes sign past 1.9 mu g)."""
    fit = TyreFit(TyreSaturationConfig(friction_prior=1.0))
    edge = 0.95 * G_MPS2
    demand = np.array([0.0, 0.9 * edge, edge, 1.1 * edge, 2.0 * G_MPS2, 9.0 * G_MPS2,
                       -9.0 * G_MPS2])
    d = forecast_mps2(0.0, demand, fit)
    at_edge = shortfall_mps2(np.array([edge]), G_MPS2)[0]
    assert at_edge < -1.0  # the linear tyres over-promise at the edge
    assert np.allclose(d[2:6], at_edge) and d[6] == pytest.approx(-at_edge)
    assert d[1] > at_edge  # below the edge the shortfall grows towards it
    # at 0.5 of the friction the same demand on a road of friction 0.5 is past the edge
    wet = TyreFit(TyreSaturationConfig(friction_prior=0.5))
    assert forecast_mps2(0.0, np.array([0.0, 9.0 * G_MPS2]), wet)[1] \
        == pytest.approx(shortfall_mps2(np.array([0.5 * edge]), 0.5 * G_MPS2)[0])
    # the edge is the fitted friction's, the stiffness scale applied after it
    fitted = TyreFit(TyreSaturationConfig(friction_prior=1.0))
    _drive(fitted, 1.28, 0.6)
    mu, scale = fitted.friction, fitted.stiffness_scale
    assert mu == pytest.approx(0.6, rel=0.08) and scale == pytest.approx(1.28, rel=0.05)
    fitted_edge = 0.95 * mu * G_MPS2
    expected = fitted_edge - linear_equivalent_mps2(np.array([fitted_edge]), mu * G_MPS2)[0] / scale
    assert forecast_mps2(0.0, np.array([0.0, 9.0 * G_MPS2]), fitted)[1] == pytest.approx(expected)


@pytest.mark.parametrize("field,value", [("friction_prior", 0.0), ("friction_prior", 2.0),
                                         ("time_constant_s", math.nan), ("enabled", 1)])
def test_config_refuses_bad_values(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field if field != "friction_prior" or value == 0.0
                       else "friction_min"):
        TyreSaturationConfig(**{field: value})
