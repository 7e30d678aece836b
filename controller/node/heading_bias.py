"""The pose heading's bias as the node takes it off: 0, or with ``[heading_bias] enabled`` the
estimate learnt while the car drives (:mod:`controller.law.heading_bias_estimate`). Headings
[rad], times on the node's clock [s]."""

from __future__ import annotations

import logging
import math

from controller.law.heading_bias_estimate import HeadingBiasEstimate, HeadingBiasEstimateConfig
from controller.law.model import VehicleParams, steady_sideslip_rad
from controller.law.path import Projection

_log = logging.getLogger(__name__)
#: the bias in use is logged once it has moved by this much since it was last [rad]
LOG_STEP_RAD = 0.002


class HeadingBias:
    """The bias in use (:attr:`bias_rad`), and what the node tells it: each valid pose, with
    the car's motion then."""

    def __init__(self, config: HeadingBiasEstimateConfig) -> None:
        self.estimate = HeadingBiasEstimate(config) if config.enabled else None
        self.bias_rad = 0.0
        self._logged_rad = 0.0

    def on_pose(self, t_s: float, projection: Projection, heading_rad: float,
                speed_mps: float, lateral_acceleration_mps2: float,
                vehicle: VehicleParams) -> None:
        """A valid pose taken at ``t_s``: its projection onto the path and its heading as
        measured (the bias not taken off), and the car's speed and lateral acceleration;
        ``vehicle`` the filter's model car, whose sideslip the fit expects. The sideslip's yaw
        rate is the path's, Vx kappa, not the gyro's: a gyro's bias (0.02 rad/s is 0.002 rad
        of sideslip at 60 km/h) would be read as the heading's. A pose beyond the path's ends
        is not taken (its lateral error is the distance to the end), nor one found by a search
        of the whole path (the first, or one far from the last)."""
        if self.estimate is None:
            return
        sideslip = math.nan  # not taken: it ends the stretch
        if speed_mps > 0.0 and not (projection.off_end or projection.full_scan):
            sideslip = steady_sideslip_rad(vehicle, speed_mps,
                                           speed_mps * projection.curvature_1pm,
                                           lateral_acceleration_mps2)
        self.bias_rad = self.estimate.on_pose(
            t_s, projection.lateral_error_m, projection.heading_error_rad(heading_rad),
            speed_mps, sideslip, lateral_acceleration_mps2)
        if abs(self.bias_rad - self._logged_rad) >= LOG_STEP_RAD - 1e-12:
            _log.info("pose heading bias now %.4f rad (estimate %.4f +- %.4f)", self.bias_rad,
                      self.estimate.estimate_rad, self.estimate.sigma_rad)
            self._logged_rad = self.bias_rad

    def interrupt(self) -> None:
        """A pose not valid: the estimate's stretch ends there."""
        if self.estimate is not None:
            self.estimate.interrupt()

    def reset(self) -> None:
        """The clock stepped back: the estimate ends its stretch (not what it learnt)."""
        if self.estimate is not None:
            self.estimate.reset()
