"""The actuator's dead time, estimated while the car drives: the delay that best explains the
measured wheel angle from the commands sent, through the believed lag.

The controller's actuator model (:mod:`controller.law.actuator_model`) is a belief, and an EPS
differs from car to car, with temperature and with load: with the default belief (50 ms dead
time, 80 ms lag) on an EPS of 80 ms and 120 ms, the tubesteer profile tracked the 80 km/h lane
change 0.23 m wide. Most of a slower actuator shows as more delay, and the dead time enters
only the compensation (the state predicted over it with the commands already sent), not the
QP's design, so it can change from one cycle to the next.

Each cycle with a new wheel measurement delta(t), for every candidate dead time theta_j on a
grid (0 to ``max_dead_time_s`` in ``step_s``), the wheel is simulated over the window
[t - window, t] from the measurement there, through the lag with the believed time constant,
driven by the commands sent theta_j before, in sub-steps of the same ``step_s``: the lag's exact
discrete response is one weighted sum per candidate, and as the candidates are whole sub-steps
apart, every candidate reads the same sequence of commands, shifted (one look-up of the
commands for all, a correlation for each). The part of the window after the whole sub-steps
is the lag's exact response to the command then. The squared one-window errors are summed per
candidate with exponential forgetting (time constant ``forget_s`` of informative windows);
a window counts only if the commands moved by at least ``min_excitation_rad`` in it and the
actuator followed all of them (the node says when it follows: steering engaged, the EPS
active, no driver's hand torque; the window must start after that began). The
estimate is the candidate of least sum once ``min_evidence_s`` of informative windows are in
(the belief before), moved to another only when that one's sum is lower by the fraction
``switch_margin``. Units: s, rad; times on the node's clock.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields

import numpy as np

from controller.law.actuator_model import CommandHistory
from controller.law.field_checks import check_flags, check_positive


@dataclass(frozen=True)
class DeadTimeEstimateConfig:
    """The online dead-time estimate (see the module docstring); ``enabled`` False keeps the
    belief (``[actuator] dead_time_s``)."""

    enabled: bool = True
    max_dead_time_s: float = 0.25
    step_s: float = 0.005
    window_s: float = 0.2
    forget_s: float = 10.0
    min_excitation_rad: float = 0.005
    min_evidence_s: float = 0.5
    switch_margin: float = 0.2

    def __post_init__(self) -> None:
        check_flags(self, ["enabled"])
        # switch_margin 0: no hysteresis
        check_positive(self, [f.name for f in fields(self)[1:]], may_be_zero=["switch_margin"])
        if self.switch_margin >= 1.0:
            raise ValueError("DeadTimeEstimateConfig.switch_margin must be < 1, got "
                             f"{self.switch_margin!r}")
        if self.max_dead_time_s > 1.0 or self.step_s > self.max_dead_time_s:
            raise ValueError("DeadTimeEstimateConfig: step_s <= max_dead_time_s <= 1 s must "
                             f"hold, got {self.step_s!r}, {self.max_dead_time_s!r}")
        if self.step_s > self.window_s:
            raise ValueError("DeadTimeEstimateConfig: step_s <= window_s must hold, got "
                             f"{self.step_s!r}, {self.window_s!r}")

    @property
    def span_s(self) -> float:
        """How far back the commands must reach [s]: the window and the longest candidate."""
        return self.window_s + self.max_dead_time_s


@dataclass(frozen=True)
class _Window:
    """One window length's constants: the sub-steps' command times from its start
    [s] (for the candidates' shared sequence, one more for the remainder), the lag's decay over
    the whole sub-steps, their weights of the commands (reversed for np.convolve) and, per
    candidate, the index of its command over the remainder."""

    offsets_s: np.ndarray
    decay: float
    kernel: np.ndarray
    last: np.ndarray


class DeadTimeEstimate:
    """The estimate of one node (see the module docstring)."""

    def __init__(self, config: DeadTimeEstimateConfig, belief_s: float,
                 time_constant_s: float) -> None:
        if not 0.0 <= belief_s <= config.max_dead_time_s:
            raise ValueError(f"the believed dead time {belief_s!r} s must be within the "
                             f"estimate's candidates, 0 to {config.max_dead_time_s!r} s")
        self.config = config
        self.belief_s = belief_s
        self.time_constant_s = time_constant_s
        self.candidates_s = config.step_s * np.arange(
            round(config.max_dead_time_s / config.step_s) + 1)
        self._belief_index = self._nearest(belief_s)
        self._in_use = self._belief_index
        self._grids: dict[int, _Window] = {}
        self._measurements: deque[tuple[float, float]] = deque()
        self._cost = np.zeros(len(self.candidates_s))
        self.evidence_s = 0.0
        self._last_informative_s = math.nan
        self._following_since_s = math.nan
        self.dead_time_s = belief_s

    def reset(self) -> None:
        """Forget the window (the actuator stopped following, or the clock stepped back);
        the sums stay: the car and its EPS are the same."""
        self._measurements.clear()
        self._last_informative_s = math.nan
        self._following_since_s = math.nan

    def update(self, t_s: float, angle_rad: float, history: CommandHistory,
               following: bool = True) -> float:
        """Take in the wheel angle [rad] measured at ``t_s``, with the commands sent in
        ``history``; ``following``: whether the actuator follows the commands now (steering
        engaged, the EPS active, no driver on the wheel). A window counts only if the actuator
        has followed since before its oldest command. Returns the estimate [s]."""
        cfg = self.config
        meas = self._measurements
        if not following:
            self.reset()
            return self.dead_time_s
        if not (math.isfinite(t_s) and math.isfinite(angle_rad)):
            return self.dead_time_s
        if meas and t_s <= meas[-1][0]:
            if t_s < meas[-1][0]:
                self.reset()  # the clock stepped back
            return self.dead_time_s
        if math.isnan(self._following_since_s):
            self._following_since_s = t_s
        meas.append((t_s, angle_rad))
        while len(meas) > 1 and meas[1][0] <= t_s - cfg.window_s:
            meas.popleft()
        t0, angle0 = meas[0]
        oldest = history.oldest_s
        reach = t0 - cfg.max_dead_time_s
        if (t_s - t0 < cfg.window_s - cfg.step_s / 2 or not math.isfinite(oldest)
                or oldest > reach or self._following_since_s > reach):
            return self.dead_time_s
        count = len(self.candidates_s)
        steps = max(1, int((t_s - t0) / cfg.step_s))
        grid = self._grid(steps)
        # the command in force at the middle of sub-step i for candidate j is the one at
        # t0 + (i - j + 1/2) h: one sequence, from j = count - 1 back to i = steps (the
        # remainder of the window after the whole sub-steps)
        times, values = history.arrays()
        sequence = values[np.searchsorted(times, t0 + grid.offsets_s, side="right") - 1]
        belief = sequence[count - 1 - self._belief_index:][:steps]
        if belief.max() - belief.min() < cfg.min_excitation_rad:
            return self.dead_time_s
        # the m-th sum of the correlation is the candidate count - 1 - m's
        predicted = (grid.decay * angle0
                     + np.convolve(sequence[:-1], grid.kernel, "valid"))[::-1]
        last = sequence[grid.last]
        remainder = math.exp(-(t_s - t0 - steps * cfg.step_s) / self.time_constant_s)
        predicted = last + (predicted - last) * remainder
        dt = t_s - self._last_informative_s
        dt = min(max(dt, 0.0), cfg.window_s) if math.isfinite(dt) else 0.0
        self._cost = math.exp(-dt / cfg.forget_s) * self._cost + (predicted - angle_rad) ** 2
        self._last_informative_s = t_s
        self.evidence_s += dt
        if self.evidence_s >= cfg.min_evidence_s:
            best = int(np.argmin(self._cost))
            # a new candidate only once it explains clearly better than the one in use: the
            # sums of two neighbours differ by little more than the noise, and a dead time
            # that flips between them moves the command for nothing
            if self._cost[best] < (1.0 - cfg.switch_margin) * self._cost[self._in_use]:
                self._in_use = best
                self.dead_time_s = float(self.candidates_s[best])
        return self.dead_time_s

    def _grid(self, steps: int) -> _Window:
        """The window of ``steps`` sub-steps (kept per ``steps``: it is one of two or three)."""
        grid = self._grids.get(steps)
        if grid is None:
            count, h = len(self.candidates_s), self.config.step_s
            a = math.exp(-h / self.time_constant_s)
            grid = _Window(h * (np.arange(-(count - 1), steps + 1) + 0.5), a**steps,
                           (1.0 - a) * a ** np.arange(steps),
                           count - 1 + steps - np.arange(count))
            self._grids[steps] = grid
        return grid

    def _nearest(self, dead_time_s: float) -> int:
        return int(np.argmin(np.abs(self.candidates_s - dead_time_s)))
