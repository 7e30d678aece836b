"""The error-state filter for a pose that is old when it arrives: every measurement fused in the
order it was taken.

A localisation's pose leaves it some time after it was taken, its latency L
(``EstimatorParams.pose_latency_s``, a belief: the pose frames carry no time of their own); the
car's own sensors (yaw rate, lateral acceleration) and the node's inputs are as fresh as their
arrival. A pose fused as if taken when it arrived tells the filter where the car was L ago: the
estimate lags, and the control loop with it.

Two filters of :class:`controller.law.estimator.ErrorStateEstimator`: ``taken`` has had every
call up to the newest pose's time, in order; the calls since wait in a queue. ``current``, the
one the node reads, is a copy of ``taken`` that has had the queue's calls after it: the estimate
now from every measurement, the same as a filter that had each at the time it was taken.
A pose arriving at t: the queue's calls up to t - L go into ``taken``, then the pose at t - L,
then ``current`` is copied from ``taken`` again and the rest of the queue replayed into it
(30-100 us a call here: at L = 40 ms some fifteen calls a pose). A call older than L, and the
most L may grow by from one pose to the next (``latency_step_s``: the online estimate's step,
:mod:`controller.law.pose_latency_estimate`; 0 for a fixed belief), comes before every pose
still to arrive: it goes into ``taken`` at once, but for a pose whose first half (PosePosition,
whose arrival is the pose's time) has come and its second not yet (:meth:`expect_pose`): a
VehicleDynamics frame may come between the two. A first half whose second has not come within
``max_measurement_lag_s`` holds nothing up any more. A pose taken before a call already there (a
belief that moved faster) is refused as too old, as the filter refuses any reordered
measurement.

Counters and verdicts are ``current``'s: each measurement counted once, as last fused.
Times [s] on the node's clock, the arrival's for every call.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from controller.law.estimator import ErrorStateEstimator
from controller.law.estimator_counters import EstimatorSnapshot, Verdict
from controller.law.estimator_params import MAX_POSE_LATENCY_S, EstimatorParams
from controller.law.model import VehicleParams


class LatePoseEstimator:
    """:class:`ErrorStateEstimator`'s interface for a pose :attr:`pose_latency_s` old when it
    arrives (see the module docstring); ``update_pose`` takes the pose's arrival time."""

    def __init__(self, vehicle: VehicleParams | None = None,
                 params: EstimatorParams | None = None, latency_step_s: float = 0.0) -> None:
        self._taken = ErrorStateEstimator(vehicle, params)
        self.params = self._taken.params
        self._current = self._taken.copy()
        self._queue: deque[tuple[float, str, tuple[float, ...]]] = deque()
        self.pose_latency_s = self.params.pose_latency_s
        """The latency [s] of the next pose (``params.pose_latency_s`` at first)."""
        self._pending_s = math.nan  # a pose's first half waiting for its second (its arrival)
        if not 0.0 <= latency_step_s <= MAX_POSE_LATENCY_S:
            raise ValueError(f"latency_step_s must be in [0, {MAX_POSE_LATENCY_S}] s, got "
                             f"{latency_step_s!r}")
        self._step_s = latency_step_s

    def set_pose_latency(self, latency_s: float) -> None:
        """The latency [s] of the poses from the next on: at most ``latency_step_s`` more
        than the one before (a larger step is cut to it), never below 0 or beyond
        MAX_POSE_LATENCY_S; not a number changes nothing."""
        if math.isfinite(latency_s):
            self.pose_latency_s = min(max(latency_s, 0.0), self.pose_latency_s + self._step_s,
                                      MAX_POSE_LATENCY_S)

    @property
    def filters(self) -> tuple[ErrorStateEstimator, ErrorStateEstimator]:
        """The two filters: the one up to the newest pose's time, the one the node reads."""
        return self._taken, self._current

    @property
    def vehicle(self) -> VehicleParams:
        return self._current.vehicle

    @property
    def initialised(self) -> bool:
        return self._current.initialised

    @property
    def time_s(self) -> float:
        """The current filter's time [s]; NaN before initialisation."""
        return self._current.time_s

    @property
    def finite(self) -> bool:
        return self._current.finite

    @property
    def lateral_error_m(self) -> float:
        return self._current.lateral_error_m

    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        return self._current.estimate()

    def state(self) -> np.ndarray:
        return self._current.state()

    def snapshot(self) -> EstimatorSnapshot:
        return self._current.snapshot()

    def reset(self) -> None:
        """Drop the estimate (counters are kept: the calls waiting are counted first)."""
        self._catch_up(math.inf)
        self._taken.reset()
        self._current = self._taken.copy()
        self._pending_s = math.nan

    def set_vehicle(self, vehicle: VehicleParams, steering_rad: float) -> None:
        """:meth:`ErrorStateEstimator.set_vehicle` on both filters: the calls waiting are
        fused with the new model when their pose comes."""
        self._taken.set_vehicle(vehicle, steering_rad)
        self._current.set_vehicle(vehicle, steering_rad)

    def predict_to(self, t_s: float, speed_mps: float, curvature_1pm: float,
                   steering_rad: float) -> Verdict:
        return self._call(t_s, "predict_to", (speed_mps, curvature_1pm, steering_rad))

    def update_yaw_rate(self, t_s: float, yaw_rate_radps: float, speed_mps: float,
                        curvature_1pm: float) -> Verdict:
        return self._call(t_s, "update_yaw_rate", (yaw_rate_radps, speed_mps, curvature_1pm))

    def update_lateral_acceleration(self, t_s: float, lateral_acceleration_mps2: float,
                                    speed_mps: float, curvature_1pm: float,
                                    steering_rad: float) -> Verdict:
        return self._call(t_s, "update_lateral_acceleration",
                          (lateral_acceleration_mps2, speed_mps, curvature_1pm, steering_rad))

    def expect_pose(self, t_s: float) -> None:
        """A pose's first half arrived at ``t_s``: until its pose (or the next first half)
        comes, no call from after the time it was taken goes into ``taken``, whatever comes
        between the two halves."""
        self._pending_s = t_s

    def update_pose(self, t_s: float, e_y_m: float | None = None, e_psi_rad: float | None = None,
                    *, e_y_std_m: float | None = None,
                    e_psi_std_rad: float | None = None) -> Verdict:
        """Fuse a pose that arrived at ``t_s``, taken :attr:`pose_latency_s` before (the rest
        as :meth:`ErrorStateEstimator.update_pose`)."""
        self._pending_s = math.nan
        taken_s = t_s - self.pose_latency_s
        self._catch_up(taken_s)
        verdict = self._taken.update_pose(taken_s, e_y_m, e_psi_rad, e_y_std_m=e_y_std_m,
                                          e_psi_std_rad=e_psi_std_rad)
        current = self._taken.copy()
        for t, name, args in self._queue:
            getattr(current, name)(t, *args)
        self._current = current
        return verdict

    def _call(self, t_s: float, name: str, args: tuple[float, ...]) -> Verdict:
        verdict = getattr(self._current, name)(t_s, *args)
        if not math.isfinite(t_s):
            # refused by both filters alike (counted once: ``current`` is copied from ``taken``
            # at the next pose); queued, it would hold up every call behind it
            getattr(self._taken, name)(t_s, *args)
            return verdict
        self._queue.append((t_s, name, args))
        # before every pose still to come (see the module docstring), the one whose first half
        # has come among them
        until = t_s - self.pose_latency_s - self._step_s
        if t_s - self._pending_s > self.params.max_measurement_lag_s:
            self._pending_s = math.nan  # its second half is lost (or the localisation stopped)
        elif self._pending_s - self.pose_latency_s - self._step_s < until:
            until = self._pending_s - self.pose_latency_s - self._step_s
        self._catch_up(until)
        return verdict

    def _catch_up(self, until_s: float) -> None:
        """The waiting calls up to ``until_s`` into ``taken`` (``current`` has had them)."""
        queue = self._queue
        while queue and queue[0][0] <= until_s:
            t, name, args = queue.popleft()
            getattr(self._taken, name)(t, *args)
