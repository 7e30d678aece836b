"""What the error-state Kalman filter reports: verdicts, counters and snapshots."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from controller.law.estimator_params import ERROR_STATE_DIM


class Verdict(StrEnum):
    """What became of one call to the estimator."""

    ACCEPTED = "accepted"
    """Update: fused. predict_to: predicted (or nothing to do at the filter time)."""
    GATED = "gated"
    """The normalised innovation squared failed the chi-square gate: counted, not fused."""
    INVALID = "invalid"
    """A value was non-finite or out of its domain: refused, the filter untouched."""
    TOO_OLD = "too_old"
    """Older than the filter time (predict_to), or by more than max_measurement_lag_s (update)."""
    NOT_READY = "not_ready"
    """No estimate yet (before the first full pose, after a reset or a gap), or no inputs known."""
    REINITIALISED = "reinitialised"
    """A full pose failed the gate once too often in a row: the filter restarted from it."""



@dataclass(slots=True)
class MeasurementCounters:
    """Per measurement kind: how many calls ended how, and the last NIS computed.

    ``last_nis`` is NaN before the first gate test; ``last_nis_dof`` is its degrees of freedom
    (rows fused). ``consecutive_gated`` counts the measurements beyond the gate in a row, and
    is reset by the next one within it: the node can treat a long run of rejections (a real
    jump the filter will not follow) as a fault. ``softened``: measurements beyond the gate
    fused on its edge (``EstimatorParams.soft_gate_after``), counted neither as accepted nor
    as gated.
    The estimator counts in its own instance per kind; a snapshot holds :meth:`copy` of it, so
    what a snapshot says never changes, and changing it changes nothing in the filter.
    """

    accepted: int = 0
    gated: int = 0
    invalid: int = 0
    too_old: int = 0
    not_ready: int = 0
    consecutive_gated: int = 0
    softened: int = 0
    last_nis: float = math.nan
    last_nis_dof: int = 0

    def copy(self) -> MeasurementCounters:
        """The counts as they are now, in an object of their own."""
        return replace(self)


@dataclass(frozen=True)
class InputCounters:
    """Outcomes of :meth:`ErrorStateEstimator.predict_to`."""

    accepted: int = 0
    invalid: int = 0
    too_old: int = 0
    not_ready: int = 0


@dataclass(frozen=True)
class EstimatorSnapshot:
    """The filter at one instant, for the node and the log. Arrays are read-only copies.

    ``state`` is [e_y m, de_y m/s, e_psi rad, de_psi rad/s] (+ [d m/s^2] with the disturbance
    state) and ``covariance`` its covariance; both are NaN while not ``initialised``.
    ``time_s`` is the filter time (NaN while not initialised). ``initialisations`` counts every
    start from a pose, ``resets`` calls of ``reset()``, ``gap_resets`` estimates dropped over a
    prediction gap, ``gated_reinitialisations`` restarts after a run of gated poses,
    ``numerical_faults`` steps undone because they produced non-finite numbers.
    ``model_evaluations`` counts matrix exponentials (about one per speed quantum visited).
    """

    initialised: bool
    time_s: float
    state: np.ndarray
    covariance: np.ndarray
    disturbance_state: bool
    bank_state: bool
    pose: MeasurementCounters
    yaw_rate: MeasurementCounters
    lateral_acceleration: MeasurementCounters
    inputs: InputCounters
    initialisations: int
    resets: int
    gap_resets: int
    gated_reinitialisations: int
    numerical_faults: int
    model_evaluations: int

    @property
    def error_state(self) -> np.ndarray:
        """[e_y m, de_y m/s, e_psi rad, de_psi rad/s]."""
        return self.state[:ERROR_STATE_DIM]

    @property
    def error_covariance(self) -> np.ndarray:
        return self.covariance[:ERROR_STATE_DIM, :ERROR_STATE_DIM]

    @property
    def lateral_error_m(self) -> float:
        return float(self.state[0])

    @property
    def lateral_error_std_m(self) -> float:
        return math.sqrt(self.covariance[0, 0]) if self.initialised else math.nan

    @property
    def disturbance_mps2(self) -> float | None:
        """d_hat [m/s^2]; None for the plain filter."""
        return float(self.state[ERROR_STATE_DIM]) if self.disturbance_state else None

    @property
    def bank_mps2(self) -> float | None:
        """b_hat [m/s^2], the bank's gravity; None without the bank state."""
        return float(self.state[ERROR_STATE_DIM + 1]) if self.bank_state else None

    @property
    def disturbance_std_mps2(self) -> float | None:
        if not self.disturbance_state:
            return None
        return (math.sqrt(self.covariance[ERROR_STATE_DIM, ERROR_STATE_DIM])
                if self.initialised else math.nan)
