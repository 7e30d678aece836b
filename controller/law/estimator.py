"""Kalman filter on the error states of the path-tracking model (issue 4, "Estimation").

State x = [e_y, de_y/dt, e_psi, de_psi/dt] in [m, m/s, rad, rad/s], the absolute error variables
of :mod:`controller.law.model` (not deviations from the steady state: the MPC subtracts the steady
state itself). With ``EstimatorParams.disturbance_state`` the state is augmented by a constant
disturbance d [m/s^2] (offset-free estimation in the manner of Pannocchia and Rawlings 2003).

The filter is filterpy's ``KalmanFilter`` with F, B and Q recomputed for the speed and the time step
of every prediction (the model is speed-scheduled and the measurements arrive each at its own time).
Everything here is pure computation on values the caller passes in; there is no bus and no clock.

Time ``t_s`` is any monotonic clock in seconds (the node's receive time stamps); only differences
are used. Measurement kinds and the rows they carry:

* pose: lateral error e_y [m] and heading error e_psi [rad] computed by the node from the pose
  frames and the reference path; either row may be missing (the two pose frames travel apart).
* yaw rate r [rad/s]: measures de_psi = r - Vx kappa.
* lateral acceleration a_y [m/s^2] at the centre of gravity as an accelerometer measures it
  (specific force, the DBC's LatAccel): a_y = A[1] x + B1[1] delta + (B2[1] + Vx) Vx kappa
  (+ d, see ``accelerometer_sees_disturbance``). In absolute variables the curvature term is
  (B2[1] + Vx) Vx kappa = -(2 Cf lf - 2 Cr lr) kappa / m, not Vx^2 kappa: the latter holds for
  the deviation variables of EQUATIONS.md section 4, where the steady state absorbs the rest.

Each update first predicts to the measurement's time with the inputs last given to
:meth:`ErrorStateEstimator.predict_to`, fuses only the rows that arrived, and refuses (counts, does
not fuse) a measurement whose normalised innovation squared fails the chi-square gate, or whose
values are not finite. A missing measurement is simply not passed: the next prediction widens the
covariance.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import replace

import numpy as np
from filterpy.kalman import KalmanFilter

from controller.law.estimator_counters import (
    EstimatorSnapshot,
    InputCounters,
    MeasurementCounters,
    Verdict,
)
from controller.law.estimator_history import PredictionHistory, Segment
from controller.law.estimator_innovation import (
    REFUSED,
    WITHIN_GATE,
    InnovationGate,
    SmallInverse,
    count_fused,
    nis_2,
    on_edge,
    wrap_angle,
    wrap_rows,
)
from controller.law.estimator_model import (
    HeldInputs,
    RowSet,
    initial_covariance,
    lateral_acceleration_row,
    quiet,
    unit_rows,
)
from controller.law.estimator_params import (
    ERROR_STATE_DIM,
    EstimatorParams,
    all_finite,
    finite_sum,
    pose_arguments_ok,
)
from controller.law.estimator_transitions import TransitionCache
from controller.law.model import VehicleParams

_HEADING_ROW = 2  # e_psi's index in the state: the one angle, whose innovation is wrapped
# 0.5 as a 0-d array: numpy multiplies by it without converting a Python float each time
_HALF = np.array(0.5)

# Verdict.ACCEPTED looked up once: an enum member's lookup runs the enum metaclass's __getattr__
# hook (on Python 3.11 about ten times a plain attribute's cost), and the pose's update returns it
# on the latency path
_ACCEPTED = Verdict.ACCEPTED


class ErrorStateEstimator:
    """Kalman filter on the error states, driven by time-stamped measurements.

    Usage per event: ``predict_to`` with the latest inputs at the control tick, an ``update_*``
    per measurement that arrived, ``snapshot()`` for the controller and the log. Nothing raises on
    bad input: every call returns a :class:`Verdict` and counts it.

    Inputs (speed, curvature, steering) passed to :meth:`predict_to` are applied over the
    interval that call predicts across and held (zero-order) for the predictions that later
    updates make, until the next :meth:`predict_to`.

    A measurement stamped before the filter time is fused at its own time when the filter has
    only predicted since then, and refused as TOO_OLD otherwise
    (:mod:`controller.law.estimator_history` says how and why).
    """

    def __init__(self, vehicle: VehicleParams | None = None,
                 params: EstimatorParams | None = None) -> None:
        self.vehicle = vehicle if vehicle is not None else VehicleParams()
        self.params = params if params is not None else EstimatorParams()
        n = self.params.state_dim
        self._n = n
        self._kf = KalmanFilter(dim_x=n, dim_z=2)
        # filterpy's hook for inverting S: the 1x1 and 2x2 S of these updates in closed form
        self._kf.inv = SmallInverse().inverse
        # what the updates of a pose with both rows, e_y only or e_psi only, and of the yaw rate
        # reuse, by the state entries they measure
        self._row_sets = {rows: RowSet(unit_rows(n, rows), np.zeros((len(rows), 1)))
                          for rows in ((0, 2), (0,), (2,), (3,))}
        self._gate = InnovationGate(self.params.gate_probability, self.params.soft_gate_after)
        self._transitions = TransitionCache(self.vehicle, self.params)
        self._inputs: HeldInputs | None = None
        # the road's yaw rate Vx kappa [rad/s] the state's de_psi is relative to (with
        # ``road_yaw_acceleration``; None: the next step starts it)
        self._road_yaw_rate: float | None = None
        self._initialised = False
        self._origin_s = 0.0
        self._ticks = 0
        self._history = PredictionHistory(
            round(self.params.max_measurement_lag_s / self.params.dt_quantum_s))
        self._tallies = {kind: MeasurementCounters()
                         for kind in ("pose", "yaw_rate", "lateral_acceleration")}
        self._input_tally = {"accepted": 0, "invalid": 0, "too_old": 0, "not_ready": 0}
        self._initialisations = 0
        self._resets = 0
        self._gap_resets = 0
        self._gated_reinitialisations = 0
        self._numerical_faults = 0

    # ---- public interface -------------------------------------------------------------------

    @property
    def initialised(self) -> bool:
        return self._initialised

    @property
    def time_s(self) -> float:
        """Filter time [s]; NaN before initialisation."""
        return self._time() if self._initialised else math.nan

    def reset(self) -> None:
        """Drop the estimate (counters are kept); the next full pose initialises again."""
        self._initialised = False
        self._resets += 1

    @quiet
    def predict_to(self, t_s: float, speed_mps: float, curvature_1pm: float,
                   steering_rad: float) -> Verdict:
        """Predict to ``t_s`` [s] with these inputs applied since the filter time, and hold them.

        ``speed_mps`` Vx >= 0, ``curvature_1pm`` kappa of the reference at the nearest point
        (left turn positive), ``steering_rad`` the road-wheel angle over the interval (the latest
        measured angle). A ``t_s`` before the filter time does not move the filter (TOO_OLD), but
        the inputs are held all the same: they are the freshest the caller has.
        """
        if (not all_finite(t_s, speed_mps, curvature_1pm, steering_rad)
                or not self._speed_ok(speed_mps)):
            self._input_tally["invalid"] += 1
            return Verdict.INVALID
        self._inputs = HeldInputs(float(speed_mps), float(curvature_1pm), float(steering_rad))
        if not self._initialised:
            self._input_tally["not_ready"] += 1
            return Verdict.NOT_READY
        if self._steps_from_now(t_s) < 0:
            self._input_tally["too_old"] += 1
            return Verdict.TOO_OLD
        verdict = self._advance(t_s)
        self._input_tally[verdict.value] += 1
        return verdict

    @quiet
    def update_pose(self, t_s: float, e_y_m: float | None = None, e_psi_rad: float | None = None,
                    *, e_y_std_m: float | None = None,
                    e_psi_std_rad: float | None = None) -> Verdict:
        """Fuse the lateral error [m] and/or heading error [rad] of a pose taken at ``t_s``.

        A missing row is None. ``e_y_std_m`` / ``e_psi_std_rad`` override the configured noise
        with the frame's own standard deviations (floored at the quantisation std). The heading
        innovation is wrapped to [-pi, pi), so a heading error off by 2 pi is fused as the same
        angle. The first pose with both rows initialises the filter at ``t_s``.
        """
        tally = self._tallies["pose"]
        if not pose_arguments_ok(t_s, e_y_m, e_psi_rad, e_y_std_m, e_psi_std_rad):
            tally.invalid += 1
            return Verdict.INVALID
        p = self.params
        # the frame's stds floored: max(std, floor) as comparisons, cheaper than the builtin
        std_ey, std_epsi = p.pose_lateral_error_std_m, p.pose_heading_error_std_rad
        if e_y_std_m is not None:
            std_ey = float(e_y_std_m)
            if p.pose_lateral_error_min_std_m > std_ey:
                std_ey = p.pose_lateral_error_min_std_m
        if e_psi_std_rad is not None:
            std_epsi = float(e_psi_std_rad)
            if p.pose_heading_error_min_std_rad > std_epsi:
                std_epsi = p.pose_heading_error_min_std_rad
        if not self._initialised:
            if e_y_m is None or e_psi_rad is None:
                tally.not_ready += 1
                return Verdict.NOT_READY
            self._initialise(t_s, e_y_m, e_psi_rad, std_ey, std_epsi)
            tally.accepted += 1
            return Verdict.ACCEPTED
        if e_psi_rad is None:
            rows, z, variances = (0,), (e_y_m,), (std_ey * std_ey,)
        elif e_y_m is None:
            rows, z, variances = (2,), (e_psi_rad,), (std_epsi * std_epsi,)
        else:
            rows, z, variances = (0, 2), (e_y_m, e_psi_rad), (std_ey * std_ey, std_epsi * std_epsi)
        verdict = self._fuse_rows(tally, t_s, z, rows, variances)
        limit = p.reinitialise_after_gated_poses
        # the run of gated poses first: it is short after a fused pose, and Verdict.GATED costs
        # a call of the enum metaclass's __getattr__ hook
        if (limit > 0 and tally.consecutive_gated >= limit and verdict is Verdict.GATED
                and len(rows) == 2):
            self._initialise(t_s, e_y_m, e_psi_rad, std_ey, std_epsi)
            tally.consecutive_gated = 0
            self._gated_reinitialisations += 1
            return Verdict.REINITIALISED
        return verdict

    @quiet
    def update_yaw_rate(self, t_s: float, yaw_rate_radps: float, speed_mps: float,
                        curvature_1pm: float) -> Verdict:
        """Fuse a yaw rate r [rad/s] measured at ``t_s``: de_psi = r - Vx kappa."""
        tally = self._tallies["yaw_rate"]
        if (not all_finite(t_s, yaw_rate_radps, speed_mps, curvature_1pm)
                or not self._speed_ok(speed_mps)):
            tally.invalid += 1
            return Verdict.INVALID
        if not self._initialised:
            tally.not_ready += 1
            return Verdict.NOT_READY
        return self._fuse_rows(tally, t_s, (yaw_rate_radps - speed_mps * curvature_1pm,), (3,),
                               (self.params.yaw_rate_std_radps**2,), soft=True)

    @quiet
    def update_lateral_acceleration(self, t_s: float, lateral_acceleration_mps2: float,
                                    speed_mps: float, curvature_1pm: float,
                                    steering_rad: float) -> Verdict:
        """Fuse an accelerometer's lateral acceleration [m/s^2] (left positive) taken at ``t_s``.

        Model: a_y = A[1] x + B1[1] delta + (B2[1] + Vx) Vx kappa (+ d if
        ``accelerometer_feels_disturbance``; never the bank's b), with ``steering_rad`` the
        road-wheel angle at that time. It relies on the linear tyre model: near the friction
        limit only a tyre disturbance state (which takes up the shortfall) makes it right.
        With the plain filter on a banked road it contradicts the pose (it says the tyres do
        not push the car sideways while the car drifts): expect gated poses and restarts
        there, or use the bank's disturbance state.
        """
        tally = self._tallies["lateral_acceleration"]
        if (not all_finite(t_s, lateral_acceleration_mps2, speed_mps, curvature_1pm,
                            steering_rad) or not self._speed_ok(speed_mps)):
            tally.invalid += 1
            return Verdict.INVALID
        if not self._initialised:
            tally.not_ready += 1
            return Verdict.NOT_READY
        H, offset = lateral_acceleration_row(self.vehicle, self.params, self._n, speed_mps,
                                             curvature_1pm, steering_rad)
        R = np.array([[self.params.lateral_acceleration_std_mps2**2]])
        return self._fuse(tally, t_s, np.array([lateral_acceleration_mps2]), H, R, offset,
                          [False])

    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """(state, covariance) as fresh copies, NaN while not initialised: the part of
        :meth:`snapshot` a control cycle needs, without building the counters."""
        P = self._kf.P.copy() if self._initialised else np.full((self._n, self._n), math.nan)
        return self.state(), P

    def state(self) -> np.ndarray:
        """The state of :meth:`estimate` alone (a fresh copy, NaN while not initialised),
        without copying the covariance: what a control cycle's step needs."""
        return self._kf.x[:, 0].copy() if self._initialised else np.full(self._n, math.nan)

    @property
    def finite(self) -> bool:
        """Initialised, with every entry of the state and its covariance finite."""
        return self._initialised and finite_sum(self._kf.x, self._kf.P)

    @property
    def lateral_error_m(self) -> float:
        """e_y of the estimate [m]; NaN while not initialised."""
        return float(self._kf.x[0, 0]) if self._initialised else math.nan

    def snapshot(self) -> EstimatorSnapshot:
        """A frozen copy of the state, covariance and counters."""
        state, covariance = self.estimate()
        state.setflags(write=False)
        covariance.setflags(write=False)
        return EstimatorSnapshot(
            initialised=self._initialised,
            time_s=self.time_s,
            state=state,
            covariance=covariance,
            disturbance_state=self.params.disturbance_state,
            bank_state=self.params.bank_state,
            pose=self._tallies["pose"].copy(),
            yaw_rate=self._tallies["yaw_rate"].copy(),
            lateral_acceleration=self._tallies["lateral_acceleration"].copy(),
            inputs=InputCounters(**self._input_tally),
            initialisations=self._initialisations,
            resets=self._resets,
            gap_resets=self._gap_resets,
            gated_reinitialisations=self._gated_reinitialisations,
            numerical_faults=self._numerical_faults,
            model_evaluations=self._transitions.model_evaluations,
        )

    def set_vehicle(self, vehicle: VehicleParams, steering_rad: float) -> None:
        """Model ``vehicle`` from now on, the held road-wheel angle ``steering_rad`` [rad]
        the new model's (a non-finite one leaves the held angle). The tyre disturbance (if the
        filter has one) starts over at zero, its covariance kept: what it held was what the
        old model missed, and the new car is the law's best belief (docs/method.md says what
        carrying it over or shifting it did). The bank's state stays: the road has not
        changed. Measurements from before the change are no longer fused late (TOO_OLD)."""
        if self._initialised and self.params.disturbance_state:
            self._kf.x[ERROR_STATE_DIM, 0] = 0.0
        inputs = self._inputs
        if inputs is not None and math.isfinite(steering_rad):
            self._inputs = replace(inputs, steering_rad=float(steering_rad))
        self.vehicle = vehicle
        self._transitions.use(vehicle)
        self._history.clear()

    def copy(self) -> ErrorStateEstimator:
        """A filter of its own with this one's state, covariance, inputs, history and counters.
        The model's caches are shared: they hold what the vehicle and the params give (a
        :meth:`set_vehicle` is then due on both)."""
        new = copy.copy(self)
        new._kf = copy.copy(self._kf)  # filterpy binds new arrays: x and P alone are written
        new._kf.x, new._kf.P = self._kf.x.copy(), self._kf.P.copy()
        new._history = self._history.copy()
        new._tallies = {kind: tally.copy() for kind, tally in self._tallies.items()}
        new._input_tally = dict(self._input_tally)
        return new

    # ---- internals ---------------------------------------------------------------------------

    def _speed_ok(self, speed_mps: float) -> bool:
        return 0.0 <= speed_mps <= self.params.max_speed_mps

    def _time(self) -> float:
        return self._origin_s + self._ticks * self.params.dt_quantum_s

    def _steps_from_now(self, t_s: float) -> int:
        """Whole clock quanta from the filter time to ``t_s`` (negative: in the past)."""
        quanta = (t_s - self._time()) / self.params.dt_quantum_s
        # Far beyond every lag and gap limit, and keeps round() away from an infinite ratio. The
        # comparison first: min and max cost more than the rest of this on the latency path.
        bound = 1e15
        if -bound <= quanta <= bound:
            return round(quanta)
        return round(min(max(quanta, -bound), bound))

    def _initialise(self, t_s: float, e_y_m: float, e_psi_rad: float, std_ey: float,
                    std_epsi: float) -> None:
        x = np.zeros(self._n)
        x[0], x[2] = e_y_m, wrap_angle(e_psi_rad)
        self._kf.x = x[:, None]
        self._kf.P = initial_covariance(self.params, std_ey, std_epsi)
        # a new estimate starts no run beyond the gate (a soft run's first samples are refused)
        for tally in self._tallies.values():
            tally.consecutive_gated = 0
        self._origin_s = float(t_s)
        self._ticks = 0
        self._road_yaw_rate = None  # the pose's heading error is relative to the road now
        self._history.clear()
        self._initialised = True
        self._initialisations += 1

    def _advance(self, t_s: float) -> Verdict:
        """Predict from the filter time to ``t_s`` (no-op if not later) with the held inputs."""
        return self._advance_steps(self._steps_from_now(t_s))

    def _advance_steps(self, steps: int) -> Verdict:
        """:meth:`_advance` by ``steps`` clock quanta (no-op if not positive)."""
        if steps <= 0:
            return Verdict.ACCEPTED
        if self._inputs is None:
            return Verdict.NOT_READY
        if steps * self.params.dt_quantum_s > self.params.max_prediction_gap_s:
            self._initialised = False
            self._gap_resets += 1
            return Verdict.NOT_READY
        # No copies: filterpy's predict binds new arrays to x and P (tests check the restore)
        x, P = self._kf.x, self._kf.P
        road = self._road_yaw_rate
        self._step(self._inputs, steps, self._heading_rate_jump(self._inputs))
        if not self._finite_or_restore(x, P):
            self._history.drop_newest()
            self._ticks -= steps
            self._road_yaw_rate = road
            return Verdict.INVALID
        self._history.prune(self._ticks)
        return Verdict.ACCEPTED

    def _heading_rate_jump(self, inputs: HeldInputs) -> float:
        """The jump of de_psi [rad/s] a new step with ``inputs`` starts with: the car's yaw
        rate carries on where the road's changes (``road_yaw_acceleration``; else 0)."""
        if not self.params.road_yaw_acceleration:
            return 0.0
        road = inputs.speed_mps * inputs.curvature_1pm
        last, self._road_yaw_rate = self._road_yaw_rate, road
        return 0.0 if last is None else last - road

    def _step(self, inputs: HeldInputs, steps: int, heading_rate_jump_radps: float) -> None:
        """One recorded prediction step of ``steps`` quanta with ``inputs``, from the jump of
        de_psi [rad/s] it starts with."""
        self._history.record(self._ticks, steps, inputs, self._kf.x, self._kf.P,
                             heading_rate_jump_radps)
        self._predict(inputs, steps, heading_rate_jump_radps)
        self._ticks += steps

    def _predict(self, inputs: HeldInputs, steps: int, heading_rate_jump_radps: float = 0.0
                 ) -> None:
        transition = self._transitions.get(inputs.speed_mps, steps)
        if heading_rate_jump_radps != 0.0:
            x = self._kf.x.copy()  # a new array: the callers keep the old one to restore
            x[3, 0] += heading_rate_jump_radps
            self._kf.x = x
        self._kf.predict(u=inputs.vector, B=transition.B, F=transition.F, Q=transition.Q)

    def _fuse_rows(self, tally: MeasurementCounters, t_s: float, z: tuple[float, ...],
                   rows: tuple[int, ...], variances: tuple[float, ...],
                   soft: bool = False) -> Verdict:
        """:meth:`_fuse` of a measurement of state entries themselves (H made of unit rows,
        R diagonal), with the innovation and the gate worked out in floats: x[rows] and
        P[rows, rows] are what H x and H P H' are then, exactly, at a fraction of the cost.
        ``rows`` is a key of ``_row_sets``; the heading error's row is an angle. ``soft``: the
        kind may be fused on the gate's edge (one row only).

        The pose's update, on the latency path: each step is written for its instructions (one
        clock computation, no copies, no generators, no array but those filterpy needs).
        """
        row_set = self._row_sets[rows]
        H = row_set.H
        steps = self._steps_from_now(t_s)
        if steps < 0:  # late: the general path rewinds
            return self._fuse(tally, t_s, np.array(z), H, np.diag(variances), np.zeros(len(z)),
                              [r == _HEADING_ROW for r in rows], soft)
        if steps > 0:
            verdict = self._advance_steps(steps)
            if verdict is not Verdict.ACCEPTED:
                setattr(tally, verdict.value, getattr(tally, verdict.value) + 1)
                return verdict
        x, P = self._kf.x, self._kf.P
        dof = len(rows)
        i = rows[0]
        h0 = x.item(i, 0)
        v0 = wrap_angle(z[0] - h0) if i == _HEADING_ROW else z[0] - h0
        if dof == 1:
            # v * v, not v**2, and no division by a broken S: absurd but finite values are gated
            s = P.item(i, i) + variances[0]
            nis = v0 * v0 / s if s > 0.0 else math.inf
        else:
            j = rows[1]
            h1 = x.item(j, 0)
            v1 = wrap_angle(z[1] - h1) if j == _HEADING_ROW else z[1] - h1
            nis = nis_2(P.item(i, i) + variances[0], P.item(i, j), P.item(j, j) + variances[1],
                        v0, v1)
        scale = self._gate.admit(tally, nis, dof, soft)
        if scale == REFUSED:
            return Verdict.GATED
        if scale != WITHIN_GATE:
            variances = (on_edge(variances[0], P.item(i, i) + variances[0], scale),)
        # filterpy forms y = z - H x itself: H x + innovation keeps a wrapped heading wrapped
        z_column = row_set.z
        z_column[0, 0] = h0 + v0
        if dof == 2:
            z_column[1, 0] = h1 + v1
        if row_set.variances != variances:
            row_set.R = np.diag(variances)
            row_set.R.setflags(write=False)
            row_set.variances = variances
        self._update(z_column, row_set.R, H)
        # x and P as they were are the restore point, not copies: filterpy's update binds new
        # arrays to x and P (a test checks that a non-finite update restores the prior exactly)
        return self._fused(tally, self._ticks, x, P, scale != WITHIN_GATE)

    def _fuse(self, tally: MeasurementCounters, t_s: float, z: np.ndarray, H: np.ndarray,
              R: np.ndarray, offset: np.ndarray, wrap: list[bool], soft: bool = False
              ) -> Verdict:
        """Gate and fuse z = H x(t_s) + offset + v, v ~ N(0, R); ``soft``: on the gate's
        edge after a run beyond it (:class:`InnovationGate`)."""
        lag_steps = -self._steps_from_now(t_s)
        if lag_steps > 0:
            tick = self._ticks - lag_steps
            if (lag_steps * self.params.dt_quantum_s > self.params.max_measurement_lag_s
                    or not self._history.covers(tick)):
                tally.too_old += 1
                return Verdict.TOO_OLD
            return self._fuse_late(tally, tick, z, H, R, offset, wrap, soft)
        verdict = self._advance(t_s)
        if verdict is not Verdict.ACCEPTED:
            setattr(tally, verdict.value, getattr(tally, verdict.value) + 1)
            return verdict
        x, P = self._kf.x, self._kf.P
        hx = H @ x[:, 0]
        innovation = wrap_rows(z - offset - hx, wrap)
        S = H @ P @ H.T + R
        scale = self._gate.admit_innovation(tally, innovation, S, soft)
        if scale == REFUSED:
            return Verdict.GATED
        self._update((hx + innovation)[:, None], on_edge(R, S, scale), H)
        return self._fused(tally, self._ticks, x, P, scale != WITHIN_GATE)  # no copies (_fuse_rows)

    def _fuse_late(self, tally: MeasurementCounters, tick: int, z: np.ndarray, H: np.ndarray,
                   R: np.ndarray, offset: np.ndarray, wrap: list[bool], soft: bool = False
                   ) -> Verdict:
        """Rewind to ``tick``, fuse there, predict on to the filter time (estimator_history)."""
        saved = (self._kf.x.copy(), self._kf.P.copy(), self._ticks)
        cut, later, saved_history = self._history.rewind(tick)
        self._kf.x, self._kf.P, self._ticks = cut.x.copy(), cut.P.copy(), cut.start
        rest = cut.heading_rate_jump_radps  # one at the step's very start comes before it
        if tick > cut.start:
            self._predict(cut.inputs, tick - cut.start, rest)
            self._ticks = tick
            rest = 0.0
        x, P = self._kf.x, self._kf.P
        innovation = wrap_rows(z - offset - H @ x[:, 0], wrap)
        S = H @ P @ H.T + R
        scale = self._gate.admit_innovation(tally, innovation, S, soft)
        if scale == REFUSED:
            self._restore(saved, saved_history)
            return Verdict.GATED
        self._update((H @ x[:, 0] + innovation)[:, None], on_edge(R, S, scale), H)
        self._step(cut.inputs, cut.end - tick, rest)
        for segment in later:
            self._step(segment.inputs, segment.steps, segment.heading_rate_jump_radps)
        if not finite_sum(self._kf.x, self._kf.P):
            self._restore(saved, saved_history)
            self._numerical_faults += 1
            tally.invalid += 1
            return Verdict.INVALID
        count_fused(tally, scale != WITHIN_GATE)
        self._history.newest_fused_tick = tick
        self._history.prune(self._ticks)
        return Verdict.ACCEPTED

    def _update(self, z: np.ndarray, R: np.ndarray, H: np.ndarray) -> None:
        """filterpy's update (Joseph form) with the column ``z``, then P made exactly symmetric.

        filterpy forms y = z - H x itself: the caller hands it H x + innovation so that a wrapped
        heading innovation stays wrapped.
        """
        kf = self._kf
        # R set on the filter rather than passed: filterpy tests a passed R with np.isscalar,
        # which costs about a twentieth of the update (it is the same R either way)
        kf.R = R
        kf.update(z, None, H)  # R=None: the R just set
        # P + P.T with the transpose copied to C order first: numpy adds two C-contiguous arrays
        # on its fast path, and a strided operand costs it more than the copy (P += P.T is no
        # cheaper either: numpy buffers the overlap). The same sums, so the same bits.
        P = kf.P
        kf.P = (P + P.T.copy()) * _HALF

    def _restore(self, saved: tuple[np.ndarray, np.ndarray, int],
                 saved_history: deque[Segment]) -> None:
        self._kf.x, self._kf.P, self._ticks = saved
        self._history.restore(saved_history)

    def _fused(self, tally: MeasurementCounters, tick: int, x_before: np.ndarray,
               P_before: np.ndarray, softened: bool = False) -> Verdict:
        """Count an update at ``tick`` (``softened``: one beyond the gate, fused on its edge),
        or undo it (restore x_before, P_before) if not finite."""
        # _finite_or_restore written out, and no max() or pruning of nothing: the pose's update
        # ends here on the latency path, where a Python call costs as much as the work around it
        kf = self._kf
        if not finite_sum(kf.x, kf.P):
            self._undo(x_before, P_before)
            tally.invalid += 1
            return Verdict.INVALID
        count_fused(tally, softened)
        history = self._history
        if tick > history.newest_fused_tick:
            history.newest_fused_tick = tick
        if history.segments:
            history.prune(self._ticks)
        return _ACCEPTED

    def _finite_or_restore(self, x: np.ndarray, P: np.ndarray) -> bool:
        if finite_sum(self._kf.x, self._kf.P):
            return True
        self._undo(x, P)
        return False

    def _undo(self, x: np.ndarray, P: np.ndarray) -> None:
        """Back to (x, P) after a step that left the filter non-finite, counted; with nothing
        finite to go back to (a fault inside the filter) the next full pose starts it again."""
        self._kf.x, self._kf.P = x, P
        self._numerical_faults += 1
        if not finite_sum(x, P):
            self._initialised = False
