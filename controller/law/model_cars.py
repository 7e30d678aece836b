"""The cars the tubesteer law's model can be of, each with its own MPC and offline design.

A model car is the configured car (``[vehicle]``) with, for a car that understeers much less
than it, its rear tyres softened to the understeer gradient K the law's quick fit has learnt
(:func:`controller.law.model.with_understeer_gradient`), and, for a car that turns more slowly,
its yaw inertia raised to the yaw term J the fit has learnt
(:mod:`controller.law.understeer_estimate`). The steady gain corrects the steady state only: a
neutral car's yaw dynamics lag the strongly understeering model's by 17-28 deg at 0.5-1 Hz at
100 km/h, and a car of twice the model's inertia answers a change of direction later than the
model promises.

K moves in steps of ``[lookahead.understeer] model_step_rad_per_mps2``, never towards more
understeer, nor within ``model_beyond_rad_per_mps2`` below the configured K: a load moves K in
proportion to the mass, and a lighter or heavier car with the model's tyres is answered better
by the gain alone than by softened tyres. Nor below the K at which the model would have no
steady state at the grid's top speed (L + K Vx^2 < L / 2).

The inertia moves in a geometric series of ratio ``model_inertia_step_ratio``, never below the
configured one (a car that turns sooner than the model was tracked as well either way), up to
``model_inertia_max_ratio`` times it, once the fitted J lies beyond ``model_inertia_beyond_ratio``
times the J that the fitted K explains: J = (Iz / L) (1 / Cf + 1 / Cr) grows with softer tyres
as with more inertia, so the J compared with is that of the configured car with its rear tyres
softened to the fitted K (a neutral car's J is its softer rear tyres', not inertia), and for a K
above the configured one the configured car's J times the ratio of the two K: a load raises K in
proportion to the mass (and J with the inertia that comes with it), and tyres near their limit,
whose slip grows for the same force, raise both (the configured car itself, on the 80 km/h lane
change on mu 0.6, reads K 9 % and J 25 % above its own). That ratio is taken only for a
configured car that understeers by more than ``model_beyond_rad_per_mps2``: near a neutral one
it says nothing of a load.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import replace
from typing import NamedTuple

from controller.law.actuator_model import ActuatorModel
from controller.law.lookahead_config import LookaheadConfig
from controller.law.lookahead_mpc import LookaheadMpc
from controller.law.model import VehicleParams, with_understeer_gradient
from controller.law.understeer_estimate import yaw_term_s2

# the model moves to the fit's nearest step once the fit lies this many steps from it: a
# hysteresis, so that a fit between two steps does not swap cars each cycle
SWITCH_STEPS = 0.75
# model cars kept, each with its designs (about 0.6 MB a speed point), the configured one and
# the current one among them; the least recently used of the others is dropped first
KEPT = 4


class ModelCar(NamedTuple):
    """One car of the family: the configured car with its understeer gradient
    [rad/(m/s^2)] (its rear or front tyres softened to it) and its yaw inertia [kg m^2]."""

    gradient_rad_per_mps2: float
    yaw_inertia_kgm2: float


def model_vehicle(vehicle: VehicleParams, car: ModelCar) -> VehicleParams:
    """The configured ``vehicle`` made the model car ``car``."""
    return replace(with_understeer_gradient(vehicle, car.gradient_rad_per_mps2),
                   yaw_inertia_kgm2=car.yaw_inertia_kgm2)


class ModelCars:
    """The model's car of one law: the current one (:attr:`mpc`, :attr:`car`), the choice of
    the next from the quick fit's K and J (:meth:`target`) and the change (:meth:`switch`)."""

    def __init__(self, vehicle: VehicleParams, actuator: ActuatorModel,
                 config: LookaheadConfig) -> None:
        self.vehicle, self.actuator, self.config = vehicle, actuator, config
        #: the configured car, as a model car
        self.configured_car = ModelCar(vehicle.understeer_gradient_rad_per_mps2,
                                       vehicle.yaw_inertia_kgm2)
        #: the configured car's MPC (its designs are the ones a design file holds)
        self.configured = LookaheadMpc(vehicle, actuator, config)
        #: the current model car and its MPC
        self.car = self.configured_car
        self.mpc = self.configured
        self._mpcs: OrderedDict[ModelCar, LookaheadMpc] = OrderedDict(
            [(self.configured_car, self.configured)])
        # targets whose design failed: not tried again
        self._refused: set[ModelCar] = set()
        top = config.grid.max_mps + config.grid.step_mps / 2
        self._lowest = -vehicle.wheelbase_m / (2.0 * top * top)

    @property
    def configured_gradient(self) -> float:
        """The configured car's understeer gradient [rad/(m/s^2)]."""
        return self.configured_car.gradient_rad_per_mps2

    @property
    def gradient(self) -> float:
        """The current model car's understeer gradient [rad/(m/s^2)]."""
        return self.car.gradient_rad_per_mps2

    @property
    def vehicle_now(self) -> VehicleParams:
        """The current model car."""
        return self.mpc.vehicle

    def target(self, fitted_gradient: float, fitted_yaw_term_s2: float = math.nan
               ) -> ModelCar | None:
        """The model car to move to for the quick fit's ``fitted_gradient`` [rad/(m/s^2)] and
        ``fitted_yaw_term_s2`` [s^2] (NaN: the inertia stays), or None to stay with the
        current one."""
        if not (self.config.understeer.enabled and math.isfinite(fitted_gradient)):
            return None
        car = ModelCar(self._gradient_for(fitted_gradient),
                       self._inertia_for(fitted_gradient, fitted_yaw_term_s2))
        if car == self.car or car in self._refused:
            return None
        return car

    def _gradient_for(self, fitted: float) -> float:
        cfg = self.config.understeer
        step = cfg.model_step_rad_per_mps2
        if not (step > 0.0 and abs(fitted - self.gradient) > SWITCH_STEPS * step):
            return self.gradient
        configured = self.configured_gradient
        steps = round((fitted - configured) / step)
        steps = max(steps, math.ceil((self._lowest - configured) / step))
        if configured - fitted <= cfg.model_beyond_rad_per_mps2 or steps >= 0:
            return configured
        return configured + steps * step

    def _inertia_for(self, fitted_gradient: float, fitted_yaw_term_s2: float) -> float:
        cfg = self.config.understeer
        current = self.car.yaw_inertia_kgm2
        ratio = cfg.model_inertia_step_ratio
        if not (ratio > 1.0 and math.isfinite(fitted_yaw_term_s2) and fitted_yaw_term_s2 > 0.0):
            return current
        tyres = min(max(fitted_gradient, self._lowest), self.configured_gradient)
        # the fitted J over the J the fitted K's tyres explain
        excess = fitted_yaw_term_s2 / yaw_term_s2(with_understeer_gradient(self.vehicle, tyres))
        if fitted_gradient > self.configured_gradient > cfg.model_beyond_rad_per_mps2:
            # what raises K above the configured car's raises J too: a load (and its inertia
            # with it) in proportion, tyres near their limit (their slip grows for the same
            # force) at least as much
            excess /= fitted_gradient / self.configured_gradient
        if not math.isfinite(excess):  # a J beyond any car's (the fit's readings absurd)
            return current
        configured = self.configured_car.yaw_inertia_kgm2
        # the fit and the current car, in steps above the configured inertia
        fitted_steps = math.log(excess) / math.log(ratio)
        current_steps = math.log(current / configured) / math.log(ratio)
        if abs(fitted_steps - current_steps) <= SWITCH_STEPS:
            return current
        if excess <= cfg.model_inertia_beyond_ratio:
            return configured
        top = math.floor(math.log(cfg.model_inertia_max_ratio) / math.log(ratio) + 1e-9)
        return configured * ratio ** min(round(fitted_steps), top)

    def switch(self, target: ModelCar, speed_mps: float) -> None:
        """Make the model car ``target`` the current one, its design at ``speed_mps`` [m/s]
        built first (about 5 ms when new); if that raises, the current car stays, ``target``
        is not offered again and the error propagates."""
        mpc = self._mpcs.get(target)
        if mpc is None:
            mpc = LookaheadMpc(model_vehicle(self.vehicle, target), self.actuator, self.config)
        try:
            mpc.design_at(speed_mps)
        except Exception:
            self._refused.add(target)
            raise
        self._mpcs[target] = mpc
        self._mpcs.move_to_end(target)
        for key in list(self._mpcs):
            if len(self._mpcs) <= KEPT:
                break
            if key not in (self.configured_car, target):
                del self._mpcs[key]
        self.car, self.mpc = target, mpc

    @property
    def kept(self) -> list[ModelCar]:
        """The model cars kept, least recently used first."""
        return list(self._mpcs)
