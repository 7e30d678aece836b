"""The controller's model of the steering actuator: a dead time, then a first-order lag.

    d(delta)/dt = (u(t - dead_time_s) - delta) / time_constant_s

delta is the road-wheel angle [rad], u the commanded angle [rad] sent at time t. These are the
controller's belief about the car (its ``[actuator]`` table), not the plant's truth; the
defaults equal the emulated EPS's defaults. ``CommandHistory`` holds the commands sent within
the last dead time, which the dead-time compensation replays.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ActuatorModel:
    """Dead time [s] and lag time constant [s] of the steering actuator, as the controller
    believes them (identify them with ``python -m controller identify-actuator``)."""

    dead_time_s: float = 0.05
    time_constant_s: float = 0.08

    def __post_init__(self) -> None:
        for name in ("dead_time_s", "time_constant_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) \
                    or not math.isfinite(value) or not 0.0 <= value <= 1.0:
                raise ValueError(f"ActuatorModel.{name} must be in [0, 1] s, got {value!r}")
        if self.time_constant_s < 1e-3:
            raise ValueError("ActuatorModel.time_constant_s must be >= 0.001 s (the lag is a "
                             f"state of the prediction model), got {self.time_constant_s!r}")


class CommandHistory:
    """The commands sent [rad] with their send times [s], oldest first, kept for ``span_s``."""

    def __init__(self, span_s: float) -> None:
        self.span_s = span_s
        self._items: deque[tuple[float, float]] = deque()

    def clear(self) -> None:
        self._items.clear()

    def add(self, t_s: float, command_rad: float) -> None:
        items = self._items
        if items and t_s < items[-1][0]:
            # a clock that steps back: what was sent "later" can no longer be ordered
            items.clear()
        items.append((t_s, command_rad))
        # keep the newest command at or before t - span: it is the one still in force then
        while len(items) > 1 and items[1][0] <= t_s - self.span_s:
            items.popleft()

    @property
    def oldest_s(self) -> float:
        """The send time [s] of the oldest command kept (NaN with none)."""
        return self._items[0][0] if self._items else math.nan

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The send times [s] and the commands [rad], oldest first, as two arrays."""
        if not self._items:
            return np.zeros(0), np.zeros(0)
        times, values = zip(*self._items, strict=True)
        return np.array(times), np.array(values)

    def applied_segments(self, t0_s: float, t1_s: float, delay_s: float,
                         fallback_rad: float) -> list[tuple[float, float]]:
        """[(duration_s, command_rad)] in force at the actuator over [t0, t1]: the command sent
        at t acts from t + delay. Before the first known command, ``fallback_rad`` acts."""
        segments: list[tuple[float, float]] = []
        current = fallback_rad
        t = t0_s
        for sent_s, value in self._items:
            acts_s = sent_s + delay_s
            if acts_s <= t:
                current = value
                continue
            if acts_s >= t1_s:
                break
            segments.append((acts_s - t, current))
            t, current = acts_s, value
        if t1_s > t:
            segments.append((t1_s - t, current))
        return segments


def lag_step(angle_rad: float, command_rad: float, duration_s: float,
             time_constant_s: float) -> float:
    """The lag's exact response over ``duration_s`` to a held command."""
    return command_rad + (angle_rad - command_rad) * math.exp(-duration_s / time_constant_s)
