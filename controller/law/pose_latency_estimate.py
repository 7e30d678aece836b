"""The pose's latency, estimated while the car drives: how long before its arrival the
localisation took the pose, from the pose's heading against the gyro.

The node's ``[estimator] pose_latency_s`` is a belief, and a wrong one costs about what it is
wrong by (docs/method.md, "Sensors and an EPS unlike the emulator's"). A heading that arrives
at t is the car's at t - L; the yaw rate is the car's when it arrives. Over a window from a
pose i to the pose j about ``window_s`` later, the heading's change is the yaw rate's integral
over the window moved back by L:

    psi_j - psi_i = (1 + k) * integral of r from t_i - L to t_j - L + b (t_j - t_i) + noise,

with the gyro's scale error k and bias b. For every candidate L on a grid (0 to
``max_latency_s`` in ``step_s``) the normal equations of that fit are summed with exponential
forgetting (time constant ``forget_s`` over the windows' end times); each candidate's squared
residual follows from them. The estimate is the candidate of least residual, refined by a
parabola, once it is certain: its one-sigma uncertainty (how far from it the squared residual
grows by the residual's variance; only the yaw rate's changes tell the candidates apart, and a
straight road leaves it wide) at most ``max_sigma_s``, with ``min_windows`` windows in. The
latency in use starts at the belief. Once a certain estimate is more than ``CHANGE_SIGMAS`` of
its sigmas away from it, it moves to the estimate (followed as it changes meanwhile) by at most
``max_step_s`` a pose, so that each pose is taken after the one before (the late-pose filter,
:mod:`controller.law.late_pose`, needs them in order), and stays there until an estimate is
that far away again: an estimate within its uncertainty of the latency in use is noise, and the
loop tracks worse for a latency that moves with it. A window is evaluated when the next pose
arrives, once the gyro's frames cover its end. The same fit, offline, is
:mod:`controller.identify.pose_latency`. Units: s, rad; times on the node's clock.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields

import numpy as np

from controller.law.field_checks import check_flags, check_int, check_positive

#: the normal equations' entries per candidate: sum g^2, g dt, dt^2, g d, dt d, d^2, count
_SUMS = 7
#: the latency in use moves once the estimate is this many sigmas away from it
CHANGE_SIGMAS = 3.0


@dataclass(frozen=True)
class PoseLatencyEstimateConfig:
    """The online estimate of the pose's latency (see the module docstring); ``enabled`` False
    keeps the belief (``[estimator] pose_latency_s``)."""

    enabled: bool = False
    max_latency_s: float = 0.2
    step_s: float = 0.002
    window_s: float = 0.5
    forget_s: float = 60.0
    max_sigma_s: float = 0.004
    min_windows: int = 100
    max_step_s: float = 0.002

    def __post_init__(self) -> None:
        check_flags(self, ["enabled"])
        check_positive(self, [f.name for f in fields(self)[1:]])
        check_int(self, ["min_windows"], 1)
        if not 4 * self.step_s <= self.max_latency_s <= 0.5:
            raise ValueError("PoseLatencyEstimateConfig: 4 step_s <= max_latency_s <= 0.5 s "
                             f"must hold, got {self.step_s!r}, {self.max_latency_s!r}")
        if self.window_s > 5.0:
            # the frames of a window and the longest candidate are kept: a bound on memory
            raise ValueError(f"PoseLatencyEstimateConfig.window_s must be at most 5 s, got "
                             f"{self.window_s!r}")
        if self.max_step_s > 0.01:
            # a pose comes every 20 ms: the latency in use may not move so fast that a pose is
            # taken before the one before it
            raise ValueError(f"PoseLatencyEstimateConfig.max_step_s must be at most 0.01 s, "
                             f"got {self.max_step_s!r}")


class PoseLatencyEstimate:
    """The estimate of one node (see the module docstring)."""

    def __init__(self, config: PoseLatencyEstimateConfig, belief_s: float) -> None:
        if not 0.0 <= belief_s <= config.max_latency_s:
            raise ValueError(f"the believed pose latency {belief_s!r} s must be within the "
                             f"estimate's candidates, 0 to {config.max_latency_s!r} s")
        self.config = config
        self.candidates_s = config.step_s * np.arange(
            round(config.max_latency_s / config.step_s) + 1)
        self._sums = np.zeros((_SUMS, self.candidates_s.size))
        self._gyro: deque[tuple[float, float, float]] = deque()  # (t, r, integral)
        self._poses: deque[tuple[float, float]] = deque()  # (t, unwrapped heading)
        self.latency_s = belief_s
        """The latency in use [s]: the belief, then the estimate (moving towards it)."""
        self.estimate_s = math.nan
        """The latest certain estimate [s] (NaN before the first)."""
        self.sigma_s = math.inf
        """Its one-sigma uncertainty [s] at the latest window."""
        self._moving = False
        self._last_window_s = math.nan

    def reset(self) -> None:
        """Forget the frames (the clock stepped back); the sums stay: the localisation is the
        same."""
        self._gyro.clear()
        self._poses.clear()
        self._last_window_s = math.nan

    def on_yaw_rate(self, t_s: float, yaw_rate_radps: float) -> None:
        """A yaw rate [rad/s] that arrived at ``t_s``."""
        if not (math.isfinite(t_s) and math.isfinite(yaw_rate_radps)):
            return
        gyro = self._gyro
        integral = 0.0
        if gyro:
            t0, r0, i0 = gyro[-1]
            if t_s <= t0:
                return
            integral = i0 + 0.5 * (r0 + yaw_rate_radps) * (t_s - t0)
        gyro.append((t_s, yaw_rate_radps, integral))
        horizon = t_s - self.config.window_s - self.config.max_latency_s - 0.1
        while len(gyro) > 2 and gyro[1][0] < horizon:
            gyro.popleft()

    def on_pose(self, t_s: float, heading_rad: float) -> float:
        """A valid pose's heading [rad] that arrived at ``t_s``; returns :attr:`latency_s`.
        The window ending at the pose before is evaluated now (the gyro covers its end)."""
        if not (math.isfinite(t_s) and math.isfinite(heading_rad)):
            return self.latency_s
        poses = self._poses
        if poses and t_s <= poses[-1][0]:
            return self.latency_s
        if poses:
            last = poses[-1][1]
            heading_rad = last + math.remainder(heading_rad - last, math.tau)
        poses.append((t_s, heading_rad))
        if len(poses) >= 3:
            self._window(poses[-2])
        cfg = self.config
        while len(poses) > 2 and poses[1][0] <= t_s - cfg.window_s - 0.1:
            poses.popleft()
        self._move()
        return self.latency_s

    def _window(self, end: tuple[float, float]) -> None:
        """Add the window that ends at the pose ``end`` to the sums."""
        cfg = self.config
        t_j, psi_j = end
        # the pose about window_s before it
        start = None
        for t_i, psi_i in self._poses:
            if t_i > t_j - 0.9 * cfg.window_s:
                break
            start = (t_i, psi_i)
        if start is None:
            return
        t_i, psi_i = start
        gyro = self._gyro
        if len(gyro) < 2 or gyro[0][0] > t_i - cfg.max_latency_s or gyro[-1][0] < t_j:
            return
        times = np.fromiter((g[0] for g in gyro), float, len(gyro))
        if np.diff(times).max() > 0.1:  # a gap in the gyro's frames
            return
        integrals = np.fromiter((g[2] for g in gyro), float, len(gyro))
        c = self.candidates_s
        g = np.interp(t_j - c, times, integrals) - np.interp(t_i - c, times, integrals)
        dt, d = t_j - t_i, psi_j - psi_i
        # forgetting over the time since the window before (a pose's period, or a gap)
        since = t_j - self._last_window_s if math.isfinite(self._last_window_s) else 0.0
        self._last_window_s = t_j
        self._sums *= math.exp(-max(since, 0.0) / cfg.forget_s)
        self._sums += np.array([g * g, g * dt, np.full_like(g, dt * dt), g * d,
                                np.full_like(g, dt * d), np.full_like(g, d * d),
                                np.ones_like(g)])

    def _move(self) -> None:
        """The estimate from the sums, when certain; the latency in use towards it."""
        cfg = self.config
        s_gg, s_gt, s_tt, s_gd, s_td, s_dd, n = self._sums
        if n[0] < cfg.min_windows:
            return
        det = s_gg * s_tt - s_gt * s_gt
        if not np.all(det > 0.0):
            return
        # the squared residual of the two-parameter fit per candidate
        cost = s_dd - (s_tt * s_gd * s_gd - 2.0 * s_gt * s_gd * s_td + s_gg * s_td * s_td) / det
        best = int(np.argmin(cost))
        variance = max(float(cost[best]), 0.0) / max(float(n[0]) - 2.0, 1.0)
        self.sigma_s = latency_sigma(self.candidates_s, cost, best, variance)
        if not self.sigma_s <= cfg.max_sigma_s:
            return
        estimate = refined_minimum(self.candidates_s, cost, best)
        self.estimate_s = estimate
        gap = estimate - self.latency_s
        if not self._moving and abs(gap) <= CHANGE_SIGMAS * self.sigma_s:
            return  # within its uncertainty of the latency in use: noise, not news
        self._moving = abs(gap) > cfg.max_step_s
        step = min(max(gap, -cfg.max_step_s), cfg.max_step_s)
        self.latency_s = min(max(self.latency_s + step, 0.0), cfg.max_latency_s)


def refined_minimum(grid: np.ndarray, cost: np.ndarray, best: int) -> float:
    """The vertex of the parabola through ``cost`` at ``best`` and its neighbours on the evenly
    spaced ``grid`` (within them), or ``grid[best]`` at an end of the grid."""
    if not 0 < best < grid.size - 1:
        return float(grid[best])
    before, at, after = cost[best - 1], cost[best], cost[best + 1]
    curvature = before - 2.0 * at + after
    if not curvature > 0.0:
        return float(grid[best])
    step = float(grid[1] - grid[0])
    shift = 0.5 * (before - after) / curvature  # in steps, within [-1/2, 1/2] at a minimum
    return float(grid[best]) + step * min(max(shift, -1.0), 1.0)


def latency_sigma(grid: np.ndarray, cost: np.ndarray, best: int, variance: float) -> float:
    """The one-sigma uncertainty [s] of the latency of least squared residual ``cost`` on
    ``grid``: how far from its minimum (:func:`refined_minimum`) the cost grows by the
    residual's ``variance`` (Delta chi^2 = 1), the farther side of the two (the one side at 0,
    a bound); infinite if the grid's top end is within."""
    level = cost[best] + variance
    hi = best
    while hi + 1 < grid.size and cost[hi + 1] <= level:
        hi += 1
    if hi == grid.size - 1:
        return math.inf
    lo = best
    while lo > 0 and cost[lo - 1] <= level:
        lo -= 1

    def crossing(k: int, outside: int) -> float:
        f = (level - cost[k]) / (cost[outside] - cost[k])
        return float(grid[k] + f * (grid[outside] - grid[k]))

    centre = refined_minimum(grid, cost, best)
    sigma = crossing(hi, hi + 1) - centre
    if lo > 0:
        sigma = max(sigma, centre - crossing(lo, lo - 1))
    return sigma
