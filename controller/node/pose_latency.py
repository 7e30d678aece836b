"""The pose's latency as the node uses it: the belief (``[estimator] pose_latency_s``) or, with
``[pose_latency] enabled``, the estimate learnt while the car drives
(:mod:`controller.law.pose_latency_estimate`), and the filter that a late pose needs
(:mod:`controller.law.late_pose`). Times on the node's clock [s], headings [rad]."""

from __future__ import annotations

import logging

from controller.law.estimator import ErrorStateEstimator
from controller.law.estimator_params import EstimatorParams
from controller.law.late_pose import LatePoseEstimator
from controller.law.model import VehicleParams
from controller.law.pose_latency_estimate import PoseLatencyEstimate, PoseLatencyEstimateConfig

_log = logging.getLogger(__name__)
#: the latency in use is logged once it has moved by this much since it was last [s]
LOG_STEP_S = 0.01


class PoseLatency:
    """The latency in use (:attr:`latency_s`), and what the node tells it: the yaw rates and
    the valid poses' headings as they arrive."""

    def __init__(self, belief: EstimatorParams, config: PoseLatencyEstimateConfig) -> None:
        self.estimate = (PoseLatencyEstimate(config, belief.pose_latency_s) if config.enabled
                         else None)
        self.latency_s = belief.pose_latency_s
        self._belief_s = self._logged_s = belief.pose_latency_s
        self._step_s = config.max_step_s if config.enabled else 0.0
        self._filter: LatePoseEstimator | None = None

    def filter(self, vehicle: VehicleParams,
               params: EstimatorParams) -> ErrorStateEstimator | LatePoseEstimator:
        """The node's error-state filter: the late-pose filter if a pose can be late (a belief
        above 0, or an estimate that may find one), else the filter alone."""
        if self.estimate is None and self.latency_s <= 0.0:
            return ErrorStateEstimator(vehicle, params)
        self._filter = LatePoseEstimator(vehicle, params, self._step_s)
        return self._filter

    @property
    def late(self) -> bool:
        """Whether the node's filter takes each pose at its own time (the late-pose filter)."""
        return self._filter is not None

    def ahead_m(self, speed_mps: float) -> float:
        """How far the car has gone since the pose arriving now was taken [m]."""
        return speed_mps * self.latency_s

    def expect_pose(self, t_s: float) -> None:
        """A pose's first half arrived at ``t_s`` (:meth:`LatePoseEstimator.expect_pose`)."""
        if self._filter is not None:
            self._filter.expect_pose(t_s)

    def on_yaw_rate(self, t_s: float, yaw_rate_radps: float) -> None:
        if self.estimate is not None:
            self.estimate.on_yaw_rate(t_s, yaw_rate_radps)

    def on_pose(self, t_s: float, heading_rad: float) -> None:
        """A valid pose's heading that arrived at ``t_s``: the estimate learns from it, and
        the latency in use (the filter's for the poses to come) follows it."""
        if self.estimate is None:
            return
        self.latency_s = self.estimate.on_pose(t_s, heading_rad)
        if self._filter is not None:
            self._filter.set_pose_latency(self.latency_s)
            self.latency_s = self._filter.pose_latency_s
        if abs(self.latency_s - self._logged_s) >= LOG_STEP_S - 1e-9:
            _log.info("pose latency now %.0f ms (the [estimator] belief: %.0f ms)",
                      1e3 * self.latency_s, 1e3 * self._belief_s)
            self._logged_s = self.latency_s

    def reset(self) -> None:
        """The clock stepped back: the estimate forgets its frames (not what it learnt)."""
        if self.estimate is not None:
            self.estimate.reset()
