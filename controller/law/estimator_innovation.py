"""The innovation of the error-state Kalman filter's updates and its covariance S = H P H' + R:
angle rows wrapped, the chi-square gate on the normalised innovation squared v' S^-1 v, and
S^-1 for filterpy, in closed form for the 1x1 and 2x2 S of these updates.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import chi2

from controller.law.estimator_counters import MeasurementCounters


def wrap_angle(angle_rad: float) -> float:
    """Angle in [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def wrap_rows(residual: np.ndarray, wrap: list[bool]) -> np.ndarray:
    """The residual with its angle rows wrapped to [-pi, pi), in place (a fresh array)."""
    for i, is_angle in enumerate(wrap):
        if is_angle:
            residual[i] = wrap_angle(float(residual[i]))
    return residual


def nis_2(a: float, b: float, c: float, v0: float, v1: float) -> float:
    """v' S^-1 v for S = [[a, b], [b, c]] in closed form (S symmetric positive definite, as
    R > 0 makes it); a non-positive determinant is a broken S, never a measurement to fuse."""
    det = a * c - b * b
    return (c * v0 * v0 - 2.0 * b * v0 * v1 + a * v1 * v1) / det if det > 0.0 else math.inf


#: :meth:`InnovationGate.admit`'s answer for a measurement within the gate (S as it is)
WITHIN_GATE = 1.0
#: its answer for a measurement refused
REFUSED = 0.0
#: beyond this many times the threshold a measurement is refused even in a soft run: an
#: innovation of more than 10 of its sigmas is an outlier or a sensor gone wrong, never the
#: model's error the soft gate is for (at the friction limit the yaw rate's NIS stays within
#: about 6 thresholds)
SOFT_MAX_RATIO = 100.0


class InnovationGate:
    """The chi-square gate at ``gate_probability`` on the NIS of 1- and 2-row updates, counted
    in the measurement's :class:`MeasurementCounters`; beyond it, after ``soft_after``
    measurements in a row (0: never), a measurement is admitted on the gate's edge (see
    :class:`controller.law.estimator_params.EstimatorParams`)."""

    def __init__(self, gate_probability: float, soft_after: int = 0) -> None:
        self._threshold = {m: float(chi2.ppf(gate_probability, m)) for m in (1, 2)}
        self._soft_after = soft_after

    def admit_innovation(self, tally: MeasurementCounters, innovation: np.ndarray,
                         S: np.ndarray, soft: bool = False) -> float:
        """:meth:`admit` for the NIS of ``innovation`` with covariance ``S``."""
        if len(innovation) == 1:
            nis = float(innovation[0] ** 2 / S[0, 0])
        elif len(innovation) == 2:
            nis = nis_2(float(S[0, 0]), float(S[0, 1]), float(S[1, 1]), float(innovation[0]),
                        float(innovation[1]))
        else:
            nis = float(innovation @ np.linalg.solve(S, innovation))
        return self.admit(tally, nis, len(innovation), soft)

    def admit(self, tally: MeasurementCounters, nis: float, dof: int, soft: bool = False
              ) -> float:
        """The factor the update's S is to be scaled by for a measurement of NIS ``nis`` over
        ``dof`` rows: :data:`WITHIN_GATE` (1) within the gate; beyond it :data:`REFUSED` (0,
        counted as gated), or, for a ``soft`` kind of one row once ``soft_after`` in a row were
        beyond it and while the NIS is at most :data:`SOFT_MAX_RATIO` thresholds,
        NIS / threshold (> 1): the measurement put on the gate's edge, its NIS with the scaled
        S exactly the threshold. Its step then shrinks as its innovation grows (P threshold /
        innovation): a moderate run, the model's error, is followed. The NIS is recorded."""
        tally.last_nis, tally.last_nis_dof = nis, dof
        threshold = self._threshold[dof]
        if math.isfinite(nis) and nis <= threshold:
            return WITHIN_GATE
        tally.consecutive_gated += 1
        if (soft and dof == 1 and 0 < self._soft_after < tally.consecutive_gated
                and nis <= SOFT_MAX_RATIO * threshold):
            return nis / threshold
        tally.gated += 1
        return REFUSED


def on_edge(R: np.ndarray | float, S: np.ndarray | float, scale: float) -> np.ndarray | float:
    """The measurement noise that puts a measurement on the gate's edge: R + (scale - 1) S,
    the update's S then ``scale`` times the one gated (:meth:`InnovationGate.admit`; R itself
    within the gate). Arrays or, for one row, floats."""
    return R if scale == WITHIN_GATE else R + (scale - 1.0) * S


def count_fused(tally: MeasurementCounters, on_the_edge: bool) -> None:
    """Count a fused measurement: on the gate's edge (the run beyond it goes on) or within."""
    if on_the_edge:
        tally.softened += 1
    else:
        tally.accepted += 1
        tally.consecutive_gated = 0


class SmallInverse:
    """filterpy's hook for inverting S (:meth:`inverse`), with the array the 2x2 inverse is
    written into."""

    def __init__(self) -> None:
        self._inverse_2 = np.zeros((2, 2))
        self._inverse_2_flat = self._inverse_2.reshape(4)

    def inverse(self, S: np.ndarray) -> np.ndarray:
        """S^-1, in closed form for 1x1 and 2x2. A non-invertible S gives inf or NaN instead of
        np.linalg.inv's exception; the NIS gate refuses such an S before filterpy inverts it.

        The 2x2 inverse (the pose's, on the latency path) is worked out in Python floats, the
        same IEEE operations as the array expression of the det == 0 branch (where a Python
        division would raise), and written into an array this object owns rather than a new
        one: filterpy forms K from it at once and keeps it only as ``KalmanFilter.SI``, which
        stays the inverse of the latest update's S (a 1x1 update binds a new array to it).
        """
        shape = S.shape
        if shape == (2, 2):
            (a, b), (c, d) = S.tolist()
            det = a * d - b * c
            if det == 0.0:
                return np.array([[d, -b], [-c, a]]) / det
            flat = self._inverse_2_flat
            flat[0], flat[1], flat[2], flat[3] = d / det, -b / det, -c / det, a / det
            return self._inverse_2
        if shape == (1, 1):
            return 1.0 / S
        return np.linalg.inv(S)
