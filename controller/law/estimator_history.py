"""The late-measurement history of the error-state Kalman filter: the prediction steps it made
since its newest fused measurement, no older than ``max_measurement_lag_s``, each with the state
before it and its inputs, so that a measurement stamped before the filter time can be fused at
its own time (:class:`controller.law.estimator.ErrorStateEstimator`).

A measurement stamped before the filter time (typically: the node predicted to its control
tick, then drains frames received just before it) is fused at its own time t_m, with the same
result as if it had come in order, when the filter has only predicted since t_m: the filter
rewinds to the step t_m falls in, predicts to t_m, gates and fuses there, and predicts again to
the filter time with the same inputs. A measurement older than one already fused (true
reordering) or older than ``max_measurement_lag_s`` is refused as TOO_OLD: fusing it would
mean replaying updates whose verdicts were already returned and counted.

Times are ticks: whole clock quanta since the filter's origin. The history only keeps the steps;
the filter rewinds, predicts and fuses with them.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from controller.law.estimator_model import HeldInputs


@dataclass(frozen=True)
class Segment:
    """One prediction step: ``steps`` clock quanta from tick ``start``, from state (x, P);
    ``heading_rate_jump_radps`` the change de_psi took at the step's start, where the road's
    yaw rate changed (``EstimatorParams.road_yaw_acceleration``)."""

    start: int
    steps: int
    inputs: HeldInputs
    x: np.ndarray
    P: np.ndarray
    heading_rate_jump_radps: float

    @property
    def end(self) -> int:
        return self.start + self.steps


class PredictionHistory:
    """The prediction steps a still-acceptable late measurement can fall into, oldest first."""

    def __init__(self, lag_ticks: int) -> None:
        self._lag_ticks = lag_ticks
        self.segments: deque[Segment] = deque()
        self.newest_fused_tick = 0
        """Tick of the newest fused measurement: no measurement before it is fused any more."""

    def clear(self) -> None:
        """Forget every step and fused measurement (the filter starts again at tick 0)."""
        self.segments.clear()
        self.newest_fused_tick = 0

    def record(self, start: int, steps: int, inputs: HeldInputs, x: np.ndarray,
               P: np.ndarray, heading_rate_jump_radps: float = 0.0) -> None:
        """Keep a step of ``steps`` quanta from tick ``start`` and state (copies of) (x, P),
        with the jump of de_psi [rad/s] it starts with."""
        self.segments.append(Segment(start, steps, inputs, x.copy(), P.copy(),
                                     heading_rate_jump_radps))

    def copy(self) -> PredictionHistory:
        """The same steps in a history of its own (the steps themselves are not changed)."""
        new = PredictionHistory(self._lag_ticks)
        new.segments = deque(self.segments)
        new.newest_fused_tick = self.newest_fused_tick
        return new

    def drop_newest(self) -> None:
        """Forget the step recorded last (a prediction undone)."""
        self.segments.pop()

    def prune(self, tick: int) -> None:
        """Keep only the steps a late measurement still acceptable at filter tick ``tick`` can
        fall into."""
        oldest = max(self.newest_fused_tick, tick - self._lag_ticks)
        while self.segments and self.segments[0].end <= oldest:
            self.segments.popleft()

    def covers(self, tick: int) -> bool:
        """A measurement at ``tick`` can be fused late: not before the newest fused one, and
        within a kept step."""
        return (tick >= self.newest_fused_tick and bool(self.segments)
                and self.segments[0].start <= tick)

    def rewind(self, tick: int) -> tuple[Segment, list[Segment], deque[Segment]]:
        """Drop the steps from the one ``tick`` falls in on (``tick`` covered).

        Returns that step, the steps after it, and the steps as they were, for :meth:`restore`.
        """
        saved = deque(self.segments)
        while self.segments[-1].start > tick:
            self.segments.pop()
        cut = self.segments.pop()
        later = [s for s in saved if s.start > tick]
        return cut, later, saved

    def restore(self, saved: deque[Segment]) -> None:
        """The steps as :meth:`rewind` returned them (a late fusion undone)."""
        self.segments = saved
