"""The cars the tubesteer law's model can be of, each with its own MPC and offline design.

The configured car (``[vehicle]``), and, for a car that understeers much less than it, the
configured car with its rear tyres softened to the understeer gradient K the law's quick fit
has learnt (:func:`controller.law.model.with_understeer_gradient`), in steps of
``[lookahead.understeer] model_step_rad_per_mps2``: the steady gain of
:mod:`controller.law.understeer_estimate` corrects the steady state only, and a neutral car's
yaw dynamics lag the strongly understeering model's by 17-28 deg at 0.5-1 Hz at 100 km/h.

The model never moves towards more understeer, nor within ``model_beyond_rad_per_mps2`` below
the configured K: a load moves K in proportion to the mass, and a lighter or heavier car with
the model's tyres is answered better by the gain alone than by softened tyres. Nor below the
K at which the model would have no steady state at the grid's top speed (L + K Vx^2 < L / 2).
"""

from __future__ import annotations

import math
from collections import OrderedDict

from controller.law.actuator_model import ActuatorModel
from controller.law.lookahead_config import LookaheadConfig
from controller.law.lookahead_mpc import LookaheadMpc
from controller.law.model import VehicleParams, with_understeer_gradient

# the model moves to the fit's nearest step once the fit lies this many steps from it: a
# hysteresis, so that a fit between two steps does not swap cars each cycle
SWITCH_STEPS = 0.75
# model cars kept, each with its designs (about 0.6 MB a speed point), the configured one and
# the current one among them; the least recently used of the others is dropped first
KEPT = 4


class ModelCars:
    """The model's car of one law: the current one (:attr:`mpc`, :attr:`gradient`), the
    choice of the next from the quick fit's K (:meth:`target`) and the change (:meth:`switch`).
    """

    def __init__(self, vehicle: VehicleParams, actuator: ActuatorModel,
                 config: LookaheadConfig) -> None:
        self.vehicle, self.actuator, self.config = vehicle, actuator, config
        #: the configured car's understeer gradient [rad/(m/s^2)]
        self.configured_gradient = vehicle.understeer_gradient_rad_per_mps2
        #: the configured car's MPC (its designs are the ones a design file holds)
        self.configured = LookaheadMpc(vehicle, actuator, config)
        #: the current model car's MPC and understeer gradient
        self.mpc = self.configured
        self.gradient = self.configured_gradient
        self._mpcs: OrderedDict[float, LookaheadMpc] = OrderedDict(
            [(self.configured_gradient, self.configured)])
        # targets whose design failed: not tried again
        self._refused: set[float] = set()
        top = config.grid.max_mps + config.grid.step_mps / 2
        self._lowest = -vehicle.wheelbase_m / (2.0 * top * top)

    @property
    def vehicle_now(self) -> VehicleParams:
        """The current model car."""
        return self.mpc.vehicle

    def target(self, fitted_gradient: float) -> float | None:
        """The understeer gradient [rad/(m/s^2)] of the model car to move to for the quick
        fit's ``fitted_gradient``, or None to stay with the current one."""
        cfg = self.config.understeer
        step = cfg.model_step_rad_per_mps2
        if not (cfg.enabled and step > 0.0 and math.isfinite(fitted_gradient)
                and abs(fitted_gradient - self.gradient) > SWITCH_STEPS * step):
            return None
        configured = self.configured_gradient
        steps = round((fitted_gradient - configured) / step)
        steps = max(steps, math.ceil((self._lowest - configured) / step))
        if configured - fitted_gradient <= cfg.model_beyond_rad_per_mps2 or steps >= 0:
            target = configured
        else:
            target = configured + steps * step
        if target == self.gradient or target in self._refused:
            return None
        return target

    def switch(self, target: float, speed_mps: float) -> None:
        """Make the model car of understeer gradient ``target`` the current one, its design at
        ``speed_mps`` [m/s] built first (about 5 ms when new); if that raises, the current car
        stays, ``target`` is not offered again and the error propagates."""
        mpc = self._mpcs.get(target)
        if mpc is None:
            mpc = LookaheadMpc(with_understeer_gradient(self.vehicle, target), self.actuator,
                               self.config)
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
            if key not in (self.configured_gradient, target):
                del self._mpcs[key]
        self.mpc, self.gradient = mpc, target

    @property
    def kept(self) -> list[float]:
        """The understeer gradients of the model cars kept, least recently used first."""
        return list(self._mpcs)
