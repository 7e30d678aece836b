"""Whether a pose jumped: a position farther from where the last pose, moved on along its
heading at the measured speed, puts the car than a localisation's noise and a change of its
latency explain (a localisation jump, or an old pose replayed, which E2E lets through once its
counters start over after a silence)."""

from __future__ import annotations

import math


def pose_jumped(x_m: float, y_m: float, now_s: float,
                last_pose: tuple[float, float, float] | None, last_time_s: float | None,
                speed_mps: float, max_jump_m: float, latency_s: float) -> bool:
    """``x_m``, ``y_m`` at ``now_s`` [s] against ``last_pose`` (x [m], y [m], heading [rad]) of
    ``last_time_s`` moved on at ``speed_mps``: farther than ``max_jump_m`` plus the distance
    covered in ``latency_s`` (the times are arrivals: a change of the pose's latency moves it
    by the speed times that). False without a last pose or a speed."""
    if last_pose is None or last_time_s is None or not math.isfinite(speed_mps):
        return False
    ahead = speed_mps * (now_s - last_time_s)
    dx = x_m - (last_pose[0] + ahead * math.cos(last_pose[2]))
    dy = y_m - (last_pose[1] + ahead * math.sin(last_pose[2]))
    return not math.hypot(dx, dy) <= max_jump_m + abs(speed_mps) * latency_s
