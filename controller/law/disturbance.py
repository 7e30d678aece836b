"""The additive disturbance set W of the deviation model (paper eqs. 12-18, Table 1).

W is a box {w : |w_i| <= halfwidth_i} added to the discrete-time deviation state once per sample
(dx_{k+1} = Ad dx_k + Bd dd_k + w_k), in [m, m/s, rad, rad/s] per step of the sample time
(EQUATIONS.md section 2, decision: per step, as in eq. 18).

Two ways to get it:

* :data:`TABLE1_HALFWIDTH`, the paper's Table 1 box (the default).
* :func:`box_from_continuous_bound`, the other reading of Table 1: a bound on a continuous-time
  w(t) in dx/dt = A dx + B1 dd + w (paper eq. 12), mapped to the per-sample box.
* :func:`box_from_parameter_ranges`, eq. 16: the parameter uncertainty written as an additive
  disturbance w = (Ad - Ad_l) dx + (Bd - Bd_l) dd, bounded over the vertices l of the parameter
  box and over a box of (dx, dd). Mass and the two axle stiffnesses enter the model directly;
  friction enters through the effective cornering stiffness of a brush (Fiala) tyre at a design
  slip angle (see :func:`effective_cornering_stiffness`).

Decision (eq. 16b): as in the paper, the uncertain models are taken to be the convex hull of the
vertex models, so the bound is the maximum over the vertices of the parameter box. The discrete
matrices are not exactly affine in the parameters, so interior models can exceed the vertex
bound slightly; that is the paper's modelling assumption, kept here.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.linalg import expm

from controller.law.model import G_MPS2, ErrorModel, VehicleParams, discretise, error_model

TABLE1_HALFWIDTH = (0.03, 0.01, 0.02, 0.01)
"""Paper Table 1: |w| <= [0.03, 0.01, 0.02, 0.01] in [m, m/s, rad, rad/s] per sample."""


def _check_vector(value: tuple[float, ...], name: str, size: int, positive: bool) -> None:
    if len(value) != size:
        raise ValueError(f"{name} must have {size} entries, got {len(value)}")
    for i, v in enumerate(value):
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        if not ok or v < 0.0 or (positive and v == 0.0):
            kind = "positive" if positive else "non-negative"
            raise ValueError(f"{name}[{i}] must be a finite {kind} number, got {v!r}")


@dataclass(frozen=True)
class DisturbanceBox:
    """W = {w : |w_i| <= halfwidth[i]}, per sample, in [m, m/s, rad, rad/s]."""

    halfwidth: tuple[float, float, float, float] = TABLE1_HALFWIDTH

    def __post_init__(self) -> None:
        _check_vector(tuple(self.halfwidth), "DisturbanceBox.halfwidth", 4, positive=False)
        object.__setattr__(self, "halfwidth", tuple(float(v) for v in self.halfwidth))

    def as_array(self) -> np.ndarray:
        return np.array(self.halfwidth, dtype=float)

    def at_speed(self, params: VehicleParams, speed_mps: float, sample_time_s: float,
                 method: str = "zoh") -> DisturbanceBox:
        """The per-sample box at a grid speed: this box itself (it does not depend on speed)."""
        return self


def effective_cornering_stiffness(stiffness_npr: float, normal_load_n: float, friction: float,
                                  slip_angle_rad: float) -> float:
    """Secant stiffness F_y(alpha) / alpha of the Fiala brush tyre at ``slip_angle_rad``.

    F_y = C a - (C a)^2 / (3 mu Fz) + (C a)^3 / (27 (mu Fz)^2) below the full-sliding slip angle
    atan(3 mu Fz / C), and mu Fz beyond it (a = tan(alpha)). On a low-friction road the linear
    model's stiffness overstates the force by the ratio C / secant, which is the friction part of
    the model error of eq. 16.
    """
    for name, v in (("stiffness_npr", stiffness_npr), ("normal_load_n", normal_load_n),
                    ("friction", friction), ("slip_angle_rad", slip_angle_rad)):
        if not math.isfinite(v) or v <= 0.0:
            raise ValueError(f"{name} must be finite and positive, got {v!r}")
    f_max = friction * normal_load_n
    t = math.tan(slip_angle_rad)
    if stiffness_npr * t >= 3.0 * f_max:
        force = f_max
    else:
        x = stiffness_npr * t
        force = x - x * x / (3.0 * f_max) + x**3 / (27.0 * f_max * f_max)
    return force / slip_angle_rad


def _interval(value: tuple[float, float], name: str) -> None:
    if len(value) != 2:
        raise ValueError(f"ParameterRanges.{name} must be a (low, high) pair, got {value!r}")
    lo, hi = value
    for v in (lo, hi):
        if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"ParameterRanges.{name} must hold finite positive numbers, "
                             f"got {value!r}")
    if lo > hi:
        raise ValueError(f"ParameterRanges.{name} low {lo} is above high {hi}")


@dataclass(frozen=True)
class ParameterRanges:
    """The uncertainty box of eq. 16b around the controller's nominal VehicleParams.

    The defaults cover the paper's test matrix (1100 kg against the nominal 1412 kg; roads of
    mu 0.4 and 0.6 up to dry asphalt) and a +/-10 % error of the identified stiffnesses.

    mass_kg: true mass range [kg]. *_stiffness_scale: true per-tyre stiffness as a fraction of
    the nominal one [-]. friction: road friction coefficient range [-]. design_slip_angle_rad:
    the slip angle at which the friction effect is evaluated, the paper's 4 deg validity limit of
    the linear tyre model.
    """

    mass_kg: tuple[float, float] = (1100.0, 1412.0)
    front_stiffness_scale: tuple[float, float] = (0.9, 1.1)
    rear_stiffness_scale: tuple[float, float] = (0.9, 1.1)
    friction: tuple[float, float] = (0.4, 1.0)
    design_slip_angle_rad: float = math.radians(4.0)

    def __post_init__(self) -> None:
        for name in ("mass_kg", "front_stiffness_scale", "rear_stiffness_scale", "friction"):
            _interval(tuple(getattr(self, name)), name)
        a = self.design_slip_angle_rad
        if not math.isfinite(a) or not 0.0 < a < math.pi / 4:
            raise ValueError("ParameterRanges.design_slip_angle_rad must be in (0, pi/4), "
                             f"got {a!r}")


def vertex_vehicles(nominal: VehicleParams, ranges: ParameterRanges) -> list[VehicleParams]:
    """The 16 vertex cars (mass x front scale x rear scale x friction) as linear-model params.

    Friction is folded into each axle's stiffness as the secant stiffness at the design slip
    angle under the static axle load of that vertex's mass (Fz per tyre = m g l_other / (2 L)).
    """
    L = nominal.wheelbase_m
    cars = []
    for m, sf, sr, mu in itertools.product(ranges.mass_kg, ranges.front_stiffness_scale,
                                           ranges.rear_stiffness_scale, ranges.friction):
        fz_front = m * G_MPS2 * nominal.cg_to_rear_m / (2.0 * L)
        fz_rear = m * G_MPS2 * nominal.cg_to_front_m / (2.0 * L)
        cf = effective_cornering_stiffness(sf * nominal.cornering_stiffness_front_npr, fz_front,
                                           mu, ranges.design_slip_angle_rad)
        cr = effective_cornering_stiffness(sr * nominal.cornering_stiffness_rear_npr, fz_rear,
                                           mu, ranges.design_slip_angle_rad)
        cars.append(replace(nominal, mass_kg=float(m), cornering_stiffness_front_npr=cf,
                            cornering_stiffness_rear_npr=cr))
    return cars


def box_from_parameter_ranges(nominal: VehicleParams, ranges: ParameterRanges, speed_mps: float,
                              sample_time_s: float, state_halfwidth: tuple[float, ...],
                              input_halfwidth_rad: float, method: str = "zoh") -> DisturbanceBox:
    """The smallest box containing (Ad - Ad_l) dx + (Bd - Bd_l) dd (eq. 16c-d).

    Taken over the vertex models l of ``ranges`` and over |dx_i| <= state_halfwidth[i]
    [m, m/s, rad, rad/s], |dd| <= input_halfwidth_rad; Ad, Bd are the nominal car's discrete
    model at ``speed_mps``. For a box of (dx, dd) the maximum of each component is
    sum_j |dA_ij| x_j + |dB_i| u, attained at a vertex.
    """
    _check_vector(tuple(state_halfwidth), "state_halfwidth", 4, positive=False)
    if not math.isfinite(input_halfwidth_rad) or input_halfwidth_rad < 0.0:
        raise ValueError("input_halfwidth_rad must be finite and >= 0, "
                         f"got {input_halfwidth_rad!r}")
    xh = np.asarray(state_halfwidth, dtype=float)
    nominal_d = discretise(error_model(nominal, speed_mps), sample_time_s, method)
    bound = np.zeros(4)
    for car in vertex_vehicles(nominal, ranges):
        d = discretise(error_model(car, speed_mps), sample_time_s, method)
        dA = nominal_d.Ad - d.Ad
        dB = (nominal_d.Bd - d.Bd)[:, 0]
        bound = np.maximum(bound, np.abs(dA) @ xh + np.abs(dB) * input_halfwidth_rad)
    return DisturbanceBox(tuple(float(v) for v in bound))


def box_from_continuous_bound(model: ErrorModel, rate_halfwidth: tuple[float, ...],
                              sample_time_s: float, panels: int = 64) -> DisturbanceBox:
    """Per-sample box for a continuous-time disturbance |w_j(t)| <= rate_halfwidth[j].

    rate_halfwidth in [m/s, m/s^2, rad/s, rad/s^2] (the units of dx/dt). Over one sample the
    state moves by int_0^T exp(A s) w(T - s) ds, whose component i is at most
    sum_j int_0^T |exp(A s)_ij| ds * rate_halfwidth[j] for any w(t) within the bound. The
    integral of the smooth integrand is taken by composite Simpson with ``panels`` panels.
    """
    _check_vector(tuple(rate_halfwidth), "rate_halfwidth", 4, positive=False)
    if not math.isfinite(sample_time_s) or sample_time_s <= 0.0:
        raise ValueError(f"sample_time_s must be finite and positive, got {sample_time_s!r}")
    if panels < 2 or panels % 2:
        raise ValueError(f"panels must be an even number >= 2, got {panels!r}")
    s = np.linspace(0.0, sample_time_s, panels + 1)
    weights = np.ones(panels + 1)
    weights[1:-1:2] = 4.0
    weights[2:-1:2] = 2.0
    weights *= sample_time_s / (3.0 * panels)
    integral = sum(w * np.abs(expm(model.A * t)) for w, t in zip(weights, s, strict=True))
    bound = integral @ np.asarray(rate_halfwidth, dtype=float)
    return DisturbanceBox(tuple(float(v) for v in bound))


@dataclass(frozen=True)
class ContinuousDisturbance:
    """W given as a bound on the continuous-time w(t) of eq. 12, in [m/s, m/s^2, rad/s, rad/s^2].

    The per-sample box depends on the speed through A; see :func:`box_from_continuous_bound`.
    """

    rate_halfwidth: tuple[float, float, float, float] = TABLE1_HALFWIDTH

    def __post_init__(self) -> None:
        _check_vector(tuple(self.rate_halfwidth), "ContinuousDisturbance.rate_halfwidth", 4,
                      positive=False)
        object.__setattr__(self, "rate_halfwidth", tuple(float(v) for v in self.rate_halfwidth))

    def at_speed(self, params: VehicleParams, speed_mps: float, sample_time_s: float,
                 method: str = "zoh") -> DisturbanceBox:
        return box_from_continuous_bound(error_model(params, speed_mps), self.rate_halfwidth,
                                         sample_time_s)


@dataclass(frozen=True)
class ParameterRangeDisturbance:
    """W from parameter ranges (eq. 16) over a box of deviation states and inputs.

    state_halfwidth [m, m/s, rad, rad/s] and input_halfwidth_rad [rad] bound the (dx, dd) over
    which the model error is taken; see :func:`box_from_parameter_ranges`.
    """

    ranges: ParameterRanges
    state_halfwidth: tuple[float, float, float, float]
    input_halfwidth_rad: float

    def __post_init__(self) -> None:
        _check_vector(tuple(self.state_halfwidth), "ParameterRangeDisturbance.state_halfwidth",
                      4, positive=False)
        v = self.input_halfwidth_rad
        if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
            raise ValueError("ParameterRangeDisturbance.input_halfwidth_rad must be a finite "
                             f"number >= 0, got {v!r}")

    def at_speed(self, params: VehicleParams, speed_mps: float, sample_time_s: float,
                 method: str = "zoh") -> DisturbanceBox:
        return box_from_parameter_ranges(params, self.ranges, speed_mps, sample_time_s,
                                         self.state_halfwidth, self.input_halfwidth_rad, method)


Disturbance = DisturbanceBox | ContinuousDisturbance | ParameterRangeDisturbance
"""Any description of W: each gives the per-sample box at a speed through ``at_speed``."""
