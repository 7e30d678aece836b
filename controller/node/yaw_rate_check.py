"""A model-free plausibility check of the gyro: the heading change the pose shows over a window
against the integral of the yaw rate over the same window.

Kinematics alone relate them (d psi / dt = r in the road plane; on a bank of 0.1 the body's
gyro reads cos 0.1 of it, half a percent), so the check holds at the friction limit, where the
Kalman filter's linear tyre model does not and its gate refuses good yaw rates. With the
emulated pose's heading noise (0.002 rad: a threshold of 0.022 rad over 0.2 s) it finds a gyro
off by about 0.11 rad/s or more, held over the window: one stuck while the car turns away from
the stuck rate, within a second in a lane change. A smaller error (a bias of 0.02-0.1 rad/s,
a gyro stuck at 0 on a gentle curve) stays below it and is the filter's to absorb. A heading
correction of the localisation larger than the threshold reads as a gyro fault.

Each completed pose is compared with the pose of ``window_s`` before it: the residual is the
wrapped heading change minus the yaw rate integrated (zero-order hold of each sample) over the
same interval. It is implausible when larger than ``sigmas`` standard deviations of the two
poses' heading noise (as they report it: without it the check abstains) plus the gyro's
sampling at the window's ends; the check says so after ``poses`` implausible poses in a row,
and clears after as many plausible ones. On the emulated car's runs (its heading noise 0.002
rad: a threshold of 0.022 rad) the largest residual seen was 0.012 rad, on every packaged
scenario and at the friction limit. Times are the node's clock [s]; angles [rad].
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class YawRateCheckConfig:
    """window_s: the interval compared [s]. sigmas: the threshold in standard deviations of
    the heading difference. poses: implausible (or plausible) poses in a row that set (or clear)
    the verdict; 0 turns the check off. timing_rad: allowance [rad] for the gyro's samples not
    falling on the poses' times (10 ms at 0.5 rad/s)."""

    window_s: float = 0.2
    sigmas: float = 6.0
    poses: int = 3
    timing_rad: float = 0.005


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class YawRateCheck:
    """The check's state: the recent yaw rates and poses, and the verdict (module docstring)."""

    def __init__(self, config: YawRateCheckConfig | None = None) -> None:
        self.config = config or YawRateCheckConfig()
        self._rates: deque[tuple[float, float]] = deque()
        self._poses: deque[tuple[float, float, float]] = deque()
        self._run = 0
        self.implausible = False
        self.last_residual_rad = math.nan

    def reset(self) -> None:
        """Forget everything (a clock that stepped back, or a restart)."""
        self._rates.clear()
        self._poses.clear()
        self._run = 0
        self.implausible = False
        self.last_residual_rad = math.nan

    def on_yaw_rate(self, t_s: float, yaw_rate_radps: float) -> None:
        if not (math.isfinite(t_s) and math.isfinite(yaw_rate_radps)):
            return
        self._rates.append((t_s, yaw_rate_radps))
        horizon = t_s - 2.0 * self.config.window_s - 0.1
        while self._rates and self._rates[0][0] < horizon:
            self._rates.popleft()

    def on_pose(self, t_s: float, heading_rad: float, heading_std_rad: float) -> None:
        """A completed pose; updates :attr:`implausible`."""
        cfg = self.config
        if cfg.poses <= 0 or not (math.isfinite(t_s) and math.isfinite(heading_rad)
                                   and math.isfinite(heading_std_rad) and heading_std_rad > 0):
            # without the pose's heading accuracy the threshold is unknown: the check abstains
            return
        self._poses.append((t_s, heading_rad, heading_std_rad))
        while len(self._poses) > 1 and self._poses[1][0] <= t_s - cfg.window_s + 1e-9:
            self._poses.popleft()
        t0, psi0, std0 = self._poses[0]
        if t_s - t0 < cfg.window_s - 1e-9:
            return  # not a window of poses yet
        turned = self._integral(t0, t_s)
        if turned is None:
            return
        residual = _wrap(heading_rad - psi0) - turned
        self.last_residual_rad = residual
        threshold = cfg.sigmas * math.hypot(heading_std_rad, std0) + cfg.timing_rad
        bad = abs(residual) > threshold
        if bad == self.implausible:
            self._run = 0
            return
        self._run += 1
        if self._run >= cfg.poses:
            self.implausible, self._run = bad, 0

    def _integral(self, t0: float, t1: float) -> float | None:
        """The yaw rate integrated over [t0, t1] [rad], each sample held until the next; None
        without a sample at or before t0 and one after it."""
        rates = self._rates
        if not rates or rates[0][0] > t0 or rates[-1][0] < t1 - 0.05:
            return None
        total = 0.0
        ends = [t for t, _ in rates][1:]
        ends.append(t1)
        for (ta, ra), tb in zip(rates, ends, strict=True):
            lo, hi = max(ta, t0), min(tb, t1)
            if hi > lo:
                total += ra * (hi - lo)
        return total
