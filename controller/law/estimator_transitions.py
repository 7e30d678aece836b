"""The transitions of the error-state Kalman filter's speed-scheduled model, cached.

F, B and Q over a prediction step of whole clock quanta at a speed rounded to its quantum
(:class:`controller.law.estimator_params.EstimatorParams`), composed from LRU-cached steps of
2^k quanta: see :meth:`TransitionCache.get`.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from controller.law.estimator_model import (
    Transition,
    error_state_transition,
    process_noise_covariance,
)
from controller.law.estimator_params import EstimatorParams
from controller.law.model import VehicleParams


def _lru_get(cache: OrderedDict[tuple[int, int], Transition],
             key: tuple[int, int]) -> Transition | None:
    found = cache.get(key)
    if found is not None:
        cache.move_to_end(key)
    return found


def _lru_put(cache: OrderedDict[tuple[int, int], Transition], key: tuple[int, int],
             value: Transition, entries: int) -> None:
    cache[key] = value
    if len(cache) > entries:
        cache.popitem(last=False)


class TransitionCache:
    """F, B, Q of the filter's model by (speed, whole clock quanta), with LRU caches of
    ``params.model_cache_entries`` entries each: steps of 2^k quanta, and the steps taken."""

    def __init__(self, vehicle: VehicleParams, params: EstimatorParams) -> None:
        self.vehicle = vehicle
        self.params = params
        self._n = params.state_dim
        self._powers: OrderedDict[tuple[int, int], Transition] = OrderedDict()
        self._composed: OrderedDict[tuple[int, int], Transition] = OrderedDict()
        self.model_evaluations = 0
        """Matrix exponentials evaluated (one per speed quantum visited, while cached)."""

    def use(self, vehicle: VehicleParams) -> None:
        """Model ``vehicle`` from now on (what was cached for the old car is dropped)."""
        self.vehicle = vehicle
        self._powers.clear()
        self._composed.clear()

    def get(self, speed_mps: float, steps: int) -> Transition:
        """F, B, Q over ``steps`` clock quanta at ``speed_mps`` rounded to its quantum.

        With ZOH, F and B over any number of quanta are composed from cached steps of 2^k quanta
        (exact: x+ = F_b (F_a x + B_a u) + B_b u at one speed), so the irregular steps between
        jittered events cost a few 5x5 products instead of a matrix exponential each; Q is
        formed for the whole step (it is not the composition of its parts, see
        :class:`EstimatorParams`). Euler steps are cheap to form directly.
        """
        p = self.params
        speed_key = round(max(speed_mps, p.min_model_speed_mps) / p.speed_quantum_mps)
        if p.discretisation != "zoh":
            return error_state_transition(self.vehicle, p, speed_key * p.speed_quantum_mps,
                                          steps * p.dt_quantum_s)
        key = (speed_key, steps)
        cached = _lru_get(self._composed, key)
        if cached is not None:
            return cached
        F, B = np.eye(self._n), np.zeros((self._n, 2))
        for k in range(steps.bit_length()):
            if steps >> k & 1:
                part = self._power_step(speed_key, k)
                F, B = part.F @ F, part.F @ B + part.B
        composed = Transition(speed_mps=speed_key * p.speed_quantum_mps,
                              dt_s=steps * p.dt_quantum_s, F=F, B=B,
                              Q=process_noise_covariance(p, steps * p.dt_quantum_s))
        _lru_put(self._composed, key, composed, p.model_cache_entries)
        return composed

    def _power_step(self, speed_key: int, k: int) -> Transition:
        """The ZOH step of 2^k quanta at speed ``speed_key`` quanta, from an LRU cache.

        One matrix exponential per speed (k = 0); each larger step is the smaller one applied
        twice, F2 = F F and B2 = F B + B, as scaling and squaring inside expm would do anyway.
        """
        p = self.params
        key = (speed_key, k)
        cached = _lru_get(self._powers, key)
        if cached is not None:
            return cached
        if k == 0:
            step = error_state_transition(self.vehicle, p, speed_key * p.speed_quantum_mps,
                                          p.dt_quantum_s)
            self.model_evaluations += 1
        else:
            half = self._power_step(speed_key, k - 1)
            dt_s = (1 << k) * p.dt_quantum_s
            step = Transition(speed_mps=half.speed_mps, dt_s=dt_s, F=half.F @ half.F,
                              B=half.F @ half.B + half.B, Q=process_noise_covariance(p, dt_s))
        _lru_put(self._powers, key, step, p.model_cache_entries)
        return step
