"""The tyres' saturation ahead: how much lateral acceleration the prediction's linear tyres
over-promise at each stage, from Fiala's brush tyre at an estimated friction.

The linear tyre (F = C alpha) of the error model holds at small slip. The brush tyre, with the
same C and a force limit mu Fz (Pacejka, *Tire and Vehicle Dynamics*, ch. 3; the plant's
:mod:`plant_emulator.tyre`), gives F = F_lin (1 - u + u^2 / 3) with u = F_lin / (3 mu Fz) < 1:
at 65 % of the friction it gives 28 % less force than the linear model at the same slip. In
steady cornering each axle carries the share of the lateral force that it carries of the
weight, so both use the same fraction eta = |a| / (mu g) of their friction, a [m/s^2] being the
tyres' lateral acceleration (the accelerometer's: the car's less the bank's gravity). Then
eta = 1 - (1 - u)^3, and the linear model's lateral acceleration that the tyres turn into a is

    a_lin(a) = sign(a) 3 mu g (1 - (1 - eta)^(1/3)),

and the shortfall, which enters the prediction as a lateral-acceleration disturbance, is
D(a) = a - a_lin(a) (opposite in sign to a). The filter's tyre disturbance d is the shortfall
(and any other tyre-force error) where the car is now; the road ahead asks for v^2 kappa_k, so
the forecast at stage k is d + D(a_k) - D(a_0): the change of the shortfall along the
horizon, which the filter can only see once it has happened.

Turning in or out, the axles do not share the force as they share the weight: the road's yaw
acceleration psi'' takes I_z psi'' / L more of the front axle and as much less of the rear
(F_f = (m a l_r + I_z psi'') / L), so the front axle, nearer its friction, falls short first and
the car yaws less than its linear tyres promise. :func:`axle_forecast` takes each axle at its
own friction use, a + I_z psi'' / (m l_r) and a - I_z psi'' / (m l_f) as the car's lateral
accelerations that would load it so, and gives the lateral shortfall and the yaw-acceleration
shortfall (l_f dF_f - l_r dF_r) / I_z of the two; in steady cornering the yaw one is zero
and the lateral one D(a).

The tyres are fitted from the same relation, where the car is now: the linear model's a_lin (its
state through the a_y row) and the filter's a = a_lin + d. A tyre of stiffness s C (s the
stiffness's, or the mass's, error: a car lighter than the model has s > 1) gives exactly

    a = s a_lin - k a_lin |a_lin| + (k^2 / (3 s)) a_lin^3,    k = s^2 / (3 mu g),

linear in theta = (s, k) but for the cubic term, which is taken with the last estimate (a
fixed-point iteration, exact once the estimate settles). theta is fitted by recursive least
squares in information form with exponential forgetting towards the prior (s = 1,
``friction_prior``). A proportional error (the mass) and the saturation are told apart by how the
ratio a / a_lin changes with |a_lin|: every curve's entry and exit sweep it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from controller.law.field_checks import check_flags, check_positive
from controller.law.model import G_MPS2

# the filter's tyre disturbance scatters by about 0.1 m/s^2, and a cycle's reading is far from
# independent of the last (50 Hz against the filter's own time constants): each counts as this
_READING_STD_MPS2 = 0.5
# beyond this fraction of the friction the brush tyre's inverse steepens without bound
# (eta -> 1 needs u -> 1): the forecast takes the road's demand as at most this much
_MAX_FRICTION_USE = 0.95
# below this fraction of the friction on both axles the forecast splits the shortfall between
# them in full; from it to the edge the split fades into the lumped one (:func:`axle_forecast`)
_SPLIT_FULL_USE = 0.8


@dataclass(frozen=True)
class TyreSaturationConfig:
    """The tyre forecast of the tubesteer MPC (see the module docstring).

    ``enabled``: forecast the shortfall along the horizon (False: the filter's d at every
    stage). ``friction_prior``: mu [-] before the car has told it, and ``friction_min``,
    ``friction_max`` the range an estimate is kept in. The fit forgets with time constant
    ``time_constant_s`` [s] (towards the prior where the car tells nothing) and reads the car
    only while the linear model's |a_y| is at least ``min_lateral_acceleration_mps2``; its
    friction is never below the largest lateral acceleration the car has lately shown (the
    accelerometer's and yaw rate times speed, the smaller) over g, forgotten with the same time
    constant (:meth:`TyreFit.delivered`).
    """

    enabled: bool = True
    per_axle: bool = True
    friction_prior: float = 1.0
    friction_min: float = 0.1
    friction_max: float = 1.2
    time_constant_s: float = 3.0
    min_lateral_acceleration_mps2: float = 1.0

    def __post_init__(self) -> None:
        check_flags(self, ["enabled", "per_axle"])
        check_positive(self, [f.name for f in fields(self)[2:]])
        if not self.friction_min <= self.friction_prior <= self.friction_max:
            raise ValueError("TyreSaturationConfig: friction_min <= friction_prior <= "
                             f"friction_max must hold, got {self.friction_min!r}, "
                             f"{self.friction_prior!r}, {self.friction_max!r}")


def linear_equivalent_mps2(tyre_acceleration_mps2: np.ndarray,
                           friction_acceleration_mps2: float) -> np.ndarray:
    """a_lin [m/s^2]: the linear tyres' lateral acceleration at the slip at which brush tyres
    with friction mu g = ``friction_acceleration_mps2`` give ``tyre_acceleration_mps2``."""
    a = np.asarray(tyre_acceleration_mps2, dtype=float)
    eta = np.minimum(np.abs(a) / friction_acceleration_mps2, _MAX_FRICTION_USE)
    return np.sign(a) * 3.0 * friction_acceleration_mps2 * (1.0 - np.cbrt(1.0 - eta))


def shortfall_mps2(tyre_acceleration_mps2: np.ndarray,
                   friction_acceleration_mps2: float) -> np.ndarray:
    """D(a) = a - a_lin(a) [m/s^2]: what the linear tyres over-promise at ``a``."""
    a = np.asarray(tyre_acceleration_mps2, dtype=float)
    return a - linear_equivalent_mps2(a, friction_acceleration_mps2)


class TyreFit:
    """The tyres' stiffness scale s and friction mu, as the car shows them (see the module
    docstring); updated once per cycle."""

    def __init__(self, config: TyreSaturationConfig) -> None:
        self.config = config
        k0 = 1.0 / (3.0 * config.friction_prior * G_MPS2)
        self._prior = np.array([1.0, k0])
        # the prior's information: s within about 0.2, k within about 3 k0
        self._prior_info = np.diag([1.0 / 0.2**2, 1.0 / (3.0 * k0) ** 2])
        # the largest |lateral acceleration| the tyres have delivered lately [m/s^2], and when
        self._delivered_mps2, self._delivered_at_s = 0.0, math.nan
        self.reset()

    def reset(self) -> None:
        """Back to the prior (the car is read against another model). What the tyres have
        delivered (:meth:`delivered`) stays: it is the road's."""
        self._info = self._prior_info.copy()
        self._vector = self._prior_info @ self._prior
        self._theta = self._prior.copy()
        self.stiffness_scale, self._fitted_friction = 1.0, self.config.friction_prior
        self._set_friction()

    def delivered(self, now_s: float, lateral_acceleration_mps2: float,
                  centripetal_mps2: float) -> None:
        """Take in the car's lateral acceleration at ``now_s`` [s] twice over, as the
        accelerometer reads it and as yaw rate times speed [m/s^2]: the road has at least the
        friction its tyres use, so :attr:`friction` is never below the smaller of the two
        |readings| / g, the largest lately (forgotten with ``time_constant_s``). Both sensors
        must agree: one glitch of either does not raise the bound. A model that answers
        sooner than the car (more yaw inertia, a longer lag) reads the car's lag as a
        saturation, and without the bound the fit's friction fell to its minimum on a dry
        road, every reading of the understeer fit's gate then held back as saturated."""
        if not all(map(math.isfinite, (now_s, lateral_acceleration_mps2, centripetal_mps2))):
            return
        used = min(abs(lateral_acceleration_mps2), abs(centripetal_mps2))
        dt = now_s - self._delivered_at_s
        keep = math.exp(-dt / self.config.time_constant_s) if dt > 0.0 else 1.0
        self._delivered_mps2 = max(used, keep * self._delivered_mps2)
        self._delivered_at_s = now_s
        self._set_friction()

    def _set_friction(self) -> None:
        cfg = self.config
        mu = max(self._fitted_friction, self._delivered_mps2 / G_MPS2)
        self.friction = float(min(max(mu, cfg.friction_min), cfg.friction_max))

    def update(self, linear_mps2: float, disturbance_mps2: float, dt_s: float) -> None:
        """Take in the linear model's lateral acceleration [m/s^2] and the filter's tyre
        disturbance d [m/s^2] now, ``dt_s`` [s] after the last update."""
        cfg = self.config
        if not (math.isfinite(linear_mps2) and math.isfinite(disturbance_mps2) and dt_s > 0.0):
            return
        keep = math.exp(-dt_s / cfg.time_constant_s)
        self._info = keep * self._info + (1.0 - keep) * self._prior_info
        self._vector = keep * self._vector + (1.0 - keep) * (self._prior_info @ self._prior)
        if abs(linear_mps2) >= cfg.min_lateral_acceleration_mps2:
            phi = np.array([linear_mps2, -linear_mps2 * abs(linear_mps2)])
            s_last, k_last = max(self._theta[0], 0.5), max(self._theta[1], 0.0)
            cubic = k_last * k_last / (3.0 * s_last) * linear_mps2**3
            weight = 1.0 / _READING_STD_MPS2**2
            self._info += weight * np.outer(phi, phi)
            self._vector += weight * phi * (linear_mps2 + disturbance_mps2 - cubic)
        self._theta = np.linalg.solve(self._info, self._vector)
        s, k = self._theta
        self.stiffness_scale = float(min(max(s, 0.5), 2.0))
        self._fitted_friction = (cfg.friction_max if k <= 0.0
                                 else self.stiffness_scale**2 / (3.0 * k * G_MPS2))
        self._set_friction()


def fitted_shortfall_mps2(tyre_acceleration_mps2: np.ndarray, fit: TyreFit) -> np.ndarray:
    """D(a) [m/s^2] with the fit's stiffness scale and friction, a demand beyond the forecast's
    edge taken at the edge: a road asking more than the tyres have gets what they have (a -
    a_lin of a demand past it would grow without bound, and change sign past 1.9 mu g, though
    no slip makes the tyres give more)."""
    edge = _MAX_FRICTION_USE * fit.friction * G_MPS2
    a = np.clip(np.asarray(tyre_acceleration_mps2, dtype=float), -edge, edge)
    return a - linear_equivalent_mps2(a, fit.friction * G_MPS2) / fit.stiffness_scale


def forecast_mps2(disturbance_mps2: float, tyre_demand_mps2: np.ndarray,
                  fit: TyreFit) -> np.ndarray:
    """d_k = d + D(a_k) - D(a_0) [m/s^2] for the tyres' demands a_0..a_N [m/s^2] (the road's
    v^2 kappa_k less the bank's gravity), with the fit's stiffness scale and friction."""
    short = fitted_shortfall_mps2(tyre_demand_mps2, fit)
    return disturbance_mps2 + short - short[0]


def axle_forecast(disturbance_mps2: float, tyre_demand_mps2: np.ndarray,
                  road_yaw_acceleration_radps2: np.ndarray, fit: TyreFit,
                  mass_kg: float, yaw_inertia_kgm2: float, cg_to_front_m: float,
                  cg_to_rear_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(d_k [m/s^2], m_k [rad/s^2]): the lateral and the yaw-acceleration disturbance the
    tyres' shortfall makes at the demands a_k and the road's yaw accelerations psi''_k, each
    axle at its own friction use. Turning in, the front axle carries more than its share of
    the weight's (F_f = (m a l_r + I_z psi'') / L), so it saturates first and the car yaws
    less than its linear tyres promise; in steady cornering both use the same fraction and the
    yaw shortfall is zero (then d_k is :func:`forecast_mps2`'s). From 0.8 of the friction on
    either axle to the forecast's edge the split fades into the lumped forecast, with no yaw
    at the edge."""
    a = np.asarray(tyre_demand_mps2, dtype=float)
    j = yaw_inertia_kgm2 * np.asarray(road_yaw_acceleration_radps2, dtype=float) / mass_kg
    lf, lr = cg_to_front_m, cg_to_rear_m
    a_front, a_rear = a + j / lr, a - j / lf
    front, rear = fitted_shortfall_mps2(a_front, fit), fitted_shortfall_mps2(a_rear, fit)
    lateral = (lr * front + lf * rear) / (lf + lr)
    yaw = mass_kg * lf * lr * (front - rear) / ((lf + lr) * yaw_inertia_kgm2)
    # as an axle nears the forecast's edge the split fades into the lumped shortfall and no
    # yaw, reached at the edge, so that a road asking an axle for more than its tyres have (a
    # lateral step of the path, a map's kink) does not forecast a car that cannot yaw at all
    # (the edge's linear equivalent is twice its force), and the forecast stays continuous
    use = np.maximum(np.abs(a_front), np.abs(a_rear)) / (fit.friction * G_MPS2)
    split = np.clip((_MAX_FRICTION_USE - use) / (_MAX_FRICTION_USE - _SPLIT_FULL_USE), 0.0, 1.0)
    lateral = split * lateral + (1.0 - split) * fitted_shortfall_mps2(a, fit)
    return disturbance_mps2 + lateral - lateral[0], split * yaw
