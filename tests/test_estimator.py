"""The error-state Kalman filter (issue 4, "Estimation") against simulated linear systems.

The truth is built here from controller.law.model directly (ZOH of the error model, the disturbance
column discretised on its own, Q from the uniform box), not from the estimator's own transition.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import solve_discrete_are
from scipy.stats import chi2

from controller.law.estimator import ErrorStateEstimator
from controller.law.estimator_counters import EstimatorSnapshot, Verdict
from controller.law.estimator_model import (
    disturbance_steady_state,
    error_state_transition,
    process_noise_covariance,
)
from controller.law.estimator_params import EstimatorParams
from controller.law.model import (
    G_MPS2,
    ErrorModel,
    VehicleParams,
    discretise,
    error_model,
    steady_state,
)

VEHICLE = VehicleParams()
SPEED_MPS = 16.7
CURVATURE_1PM = 1.0 / 150.0
BANK_MPS2 = G_MPS2 * math.sin(math.atan(0.1))


# ---- the simulated truth ------------------------------------------------------------------------

@dataclass(frozen=True)
class TruthStep:
    """x+ = F x + B [delta, psi_des_dot] + G d + w, built independently of the estimator."""

    F: np.ndarray
    B: np.ndarray
    G: np.ndarray
    Q: np.ndarray

    def noise(self, rng: np.random.Generator) -> np.ndarray:
        """One draw of w ~ N(0, Q) (Q is diagonal)."""
        return rng.standard_normal(4) * np.sqrt(np.diag(self.Q))


@functools.lru_cache(maxsize=4096)
def truth_step(speed_mps: float, dt_s: float, params: EstimatorParams) -> TruthStep:
    model = error_model(VEHICLE, speed_mps)
    plain = discretise(model, dt_s)
    # The ZOH integral of e^{A tau} over the step applied to the disturbance direction.
    as_input = ErrorModel(speed_mps, model.A, np.array([0.0, 1.0, 0.0, 0.0]), np.zeros(4))
    G = discretise(as_input, dt_s).Bd[:, 0]
    w = np.array(params.process_noise_bound)
    Q = np.diag(w**2 / 3.0 * dt_s / 0.02)
    return TruthStep(plain.Ad, np.hstack([plain.Bd, plain.Ed]), G, Q)


def lqr_gain(speed_mps: float, dt_s: float = 0.02) -> np.ndarray:
    """u = K x with Ad + Bd K Schur stable: the test's stand-in for the MPC."""
    d = discretise(error_model(VEHICLE, speed_mps), dt_s)
    Qc, Rc = np.diag([1.0, 0.1, 1.0, 0.1]), np.array([[10.0]])
    P = solve_discrete_are(d.Ad, d.Bd, Qc, Rc)
    return -np.linalg.solve(Rc + d.Bd.T @ P @ d.Bd, d.Bd.T @ P @ d.Ad)[0]


def lateral_acceleration(x: np.ndarray, steering_rad: float, speed_mps: float,
                         curvature_1pm: float) -> float:
    """Specific force along y: d2e_y/dt2 + Vx^2 kappa without the disturbance (a bank)."""
    m = error_model(VEHICLE, speed_mps)
    psi_des_dot = speed_mps * curvature_1pm
    return float(m.A[1] @ x + m.B1[1] * steering_rad + m.B2[1] * psi_des_dot
                 + speed_mps * psi_des_dot)


@dataclass
class Run:
    truth: np.ndarray        # (k, 4) true error state at the pose times
    disturbance: np.ndarray  # (k,) true d
    estimate: np.ndarray     # (k, n)
    covariance: np.ndarray   # (k, n, n)
    nis: dict[str, list[float]]
    final: EstimatorSnapshot | None = None


def simulate(params: EstimatorParams, rng: np.random.Generator, duration_s: float, *,
             disturbance_mps2: float | None = None, feedback_on_estimate: bool = False,
             truth_noise_scale: float = 1.0, use_lateral_acceleration: bool = True) -> Run:
    """Events every 10 ms (yaw rate, lateral acceleration) with pose every 20 ms, jittered.

    With ``disturbance_mps2`` None the disturbance follows the estimator's own random walk
    (consistency runs); otherwise it is that constant. The steering is an LQR on the truth, or on
    the estimate with the disturbance-aware steady state (``feedback_on_estimate``).
    """
    est = ErrorStateEstimator(VEHICLE, params)
    K = lqr_gain(SPEED_MPS)
    q = params.dt_quantum_s
    n_events = round(duration_s / 0.01)
    jitter = 5 * rng.integers(-4, 5, size=n_events)  # +-2 ms in 0.5 ms steps
    jitter[0] = 0
    ticks = np.arange(n_events) * 100 + jitter  # in quanta of 0.1 ms
    x = np.array([0.3, 0.0, 0.02, 0.0])
    x[1] = rng.normal(0.0, params.initial_lateral_speed_std_mps)
    x[3] = rng.normal(0.0, params.initial_heading_rate_std_radps)
    if disturbance_mps2 is not None:
        d = disturbance_mps2
    elif params.disturbance_state:
        d = rng.normal(0.0, params.disturbance_initial_std_mps2)
    else:
        d = 0.0
    r_pose = np.array([params.pose_lateral_error_std_m, params.pose_heading_error_std_rad])
    steering = steady_state(error_model(VEHICLE, SPEED_MPS), CURVATURE_1PM).steering_rad
    out = Run([], [], [], [], {"pose": [], "yaw_rate": [], "lateral_acceleration": []})
    for k in range(n_events):
        t = ticks[k] * q
        speed = round((SPEED_MPS + 0.5 * math.sin(0.7 * t)) / 0.25) * 0.25  # on the model grid
        if k > 0:
            dt = (ticks[k] - ticks[k - 1]) * q
            step = truth_step(speed, dt, params)
            w = step.noise(rng) * truth_noise_scale
            x = step.F @ x + step.B @ [steering, speed * CURVATURE_1PM] + step.G * d + w
            if disturbance_mps2 is None and params.disturbance_state:
                d += rng.normal(0.0, params.disturbance_random_walk_mps2_per_sqrt_s * math.sqrt(dt))
            est.predict_to(t, speed, CURVATURE_1PM, steering)
        z_rate = x[3] + speed * CURVATURE_1PM + rng.normal(0.0, params.yaw_rate_std_radps)
        if k > 0:
            assert est.update_yaw_rate(t, z_rate, speed, CURVATURE_1PM) is not Verdict.INVALID
            out.nis["yaw_rate"].append(est.snapshot().yaw_rate.last_nis)
            if use_lateral_acceleration:
                a_y = (lateral_acceleration(x, steering, speed, CURVATURE_1PM)
                       + rng.normal(0.0, params.lateral_acceleration_std_mps2))
                est.update_lateral_acceleration(t, a_y, speed, CURVATURE_1PM, steering)
                out.nis["lateral_acceleration"].append(
                    est.snapshot().lateral_acceleration.last_nis)
        if k % 2 == 0:
            z = x[[0, 2]] + rng.normal(0.0, r_pose)
            assert est.update_pose(t, z[0], z[1]) is not Verdict.INVALID
            snap = est.snapshot()
            if k > 0:
                out.nis["pose"].append(snap.pose.last_nis)
            out.truth.append(x.copy())
            out.disturbance.append(d)
            out.estimate.append(snap.state.copy())
            out.covariance.append(snap.covariance.copy())
            model = error_model(VEHICLE, speed)
            if feedback_on_estimate:
                d_hat = snap.disturbance_mps2 or 0.0
                target = disturbance_steady_state(model, CURVATURE_1PM, d_hat)
                steering = target.steering_rad + K @ (snap.error_state - target.state)
            else:
                target = steady_state(model, CURVATURE_1PM)
                steering = target.steering_rad + K @ (x - target.state)
    out.truth = np.array(out.truth)
    out.disturbance = np.array(out.disturbance)
    out.estimate = np.array(out.estimate)
    out.covariance = np.array(out.covariance)
    out.final = est.snapshot()
    return out


def full_truth(run: Run, n: int) -> np.ndarray:
    return np.column_stack([run.truth, run.disturbance])[:, :n]


# ---- consistency ------------------------------------------------------------------------------

@pytest.mark.parametrize("disturbance_state", [False, True], ids=["plain", "offset_free"])
def test_nees_and_nis_are_consistent_with_the_reported_covariance(disturbance_state):
    params = EstimatorParams(disturbance_state=disturbance_state)
    n = params.state_dim
    runs = 24
    rng = np.random.default_rng(2019_0693 + n)
    nees, nis = [], {"pose": [], "yaw_rate": [], "lateral_acceleration": []}
    for _ in range(runs):
        run = simulate(params, rng, duration_s=2.0)
        err = full_truth(run, n) - run.estimate
        nees.append(np.einsum("ki,kij,kj->k", err, np.linalg.inv(run.covariance), err))
        for kind, values in run.nis.items():
            nis[kind].extend(values)
    mean_nees = np.mean(nees, axis=0)  # Monte-Carlo average at each pose time
    lo, hi = chi2.ppf([0.005, 0.995], runs * n) / runs
    inside = np.mean((mean_nees >= lo) & (mean_nees <= hi))
    assert inside >= 0.9, f"only {inside:.0%} of the MC-averaged NEES inside [{lo:.2f}, {hi:.2f}]"
    assert 0.85 * n <= mean_nees.mean() <= 1.15 * n
    # Innovations of the optimal filter are white: their summed NIS is chi-square.
    for kind, dof in (("pose", 2), ("yaw_rate", 1), ("lateral_acceleration", 1)):
        values = np.array(nis[kind])
        lo, hi = chi2.ppf([0.0005, 0.9995], values.size * dof) / values.size
        assert lo <= values.mean() <= hi, f"{kind}: mean NIS {values.mean():.3f} not in " \
                                          f"[{lo:.3f}, {hi:.3f}] (dof {dof})"


def test_process_noise_is_the_uniform_variance_of_the_tube_box_scaled_to_the_step():
    params = EstimatorParams()
    w = np.array(params.process_noise_bound)
    np.testing.assert_allclose(np.diag(process_noise_covariance(params, 0.02)), w**2 / 3.0)
    np.testing.assert_allclose(process_noise_covariance(params, 0.005),
                               process_noise_covariance(params, 0.02) / 4.0)
    aug = EstimatorParams(disturbance_state=True, disturbance_random_walk_mps2_per_sqrt_s=0.5)
    assert process_noise_covariance(aug, 0.04)[4, 4] == pytest.approx(0.25 * 0.04)


def test_augmented_transition_matches_the_model_and_keeps_d_constant():
    params = EstimatorParams(disturbance_state=True)
    tr = error_state_transition(VEHICLE, params, SPEED_MPS, 0.02)
    truth = truth_step(SPEED_MPS, 0.02, params)
    np.testing.assert_allclose(tr.F[:4, :4], truth.F, atol=1e-12)
    np.testing.assert_allclose(tr.F[:4, 4], truth.G, atol=1e-12)
    np.testing.assert_allclose(tr.B[:4], truth.B, atol=1e-12)
    np.testing.assert_array_equal(tr.F[4], [0.0, 0.0, 0.0, 0.0, 1.0])
    np.testing.assert_array_equal(tr.B[4], [0.0, 0.0])


# ---- outliers, dropouts, order --------------------------------------------------------------

def started(params: EstimatorParams | None = None, seconds: float = 1.0) -> ErrorStateEstimator:
    """An estimator that has tracked a car holding e_y = 0.1 m, e_psi = 0.01 rad for a while."""
    est = ErrorStateEstimator(VEHICLE, params)
    est.predict_to(0.0, SPEED_MPS, 0.0, 0.0)
    for k in range(round(seconds / 0.02) + 1):
        t = k * 0.02
        est.predict_to(t, SPEED_MPS, 0.0, 0.0)
        est.update_pose(t, 0.1, 0.01)
        est.update_yaw_rate(t, 0.0, SPEED_MPS, 0.0)
    return est


def twins(params: EstimatorParams | None = None) -> tuple[ErrorStateEstimator, ...]:
    return started(params), started(params)


def test_the_state_alone_is_the_estimate_s_as_a_copy_and_nan_before_the_first_pose():
    est = ErrorStateEstimator(VEHICLE)
    assert np.isnan(est.state()).all() and est.state().shape == (4,)
    fused, _ = twins()
    state = fused.state()
    np.testing.assert_array_equal(state, fused.estimate()[0])
    state[0] = 99.0
    assert fused.state()[0] != 99.0


def test_a_two_metre_pose_jump_is_gated_counted_and_not_fused():
    fused, predicted = twins()
    t = fused.time_s + 0.02
    before = fused.snapshot().pose
    assert fused.update_pose(t, 2.1, 0.01) is Verdict.GATED
    predicted.predict_to(t, SPEED_MPS, 0.0, 0.0)
    after = fused.snapshot()
    assert after.pose.gated == before.gated + 1
    assert after.pose.consecutive_gated == 1
    assert after.pose.accepted == before.accepted
    assert after.pose.last_nis > chi2.ppf(0.999, 2)
    np.testing.assert_allclose(after.state, predicted.snapshot().state)
    np.testing.assert_allclose(after.covariance, predicted.snapshot().covariance)
    # A plausible pose afterwards is fused again and clears the run of rejections.
    assert fused.update_pose(t + 0.02, 0.1, 0.01) is Verdict.ACCEPTED
    assert fused.snapshot().pose.consecutive_gated == 0


def test_a_yaw_rate_spike_is_gated_per_kind():
    est = started()
    assert est.update_yaw_rate(est.time_s + 0.01, 0.5, SPEED_MPS, 0.0) is Verdict.GATED
    snap = est.snapshot()
    assert snap.yaw_rate.gated == 1 and snap.pose.gated == 0
    assert snap.yaw_rate.last_nis_dof == 1


def _yaw_rate_run(est: ErrorStateEstimator, yaw_rate_radps: float, samples: int,
                  start_s: float | None = None, late_s: float = 0.0,
                  ramp_radps2: float = 0.0) -> list[Verdict]:
    """Feed ``samples`` yaw rates every 10 ms (each ``late_s`` old when it arrives), rising by
    ``ramp_radps2`` from ``yaw_rate_radps``."""
    t0 = est.time_s if start_s is None else start_s
    verdicts = []
    for k in range(1, samples + 1):
        t = t0 + 0.01 * k
        est.predict_to(t, SPEED_MPS, 0.0, 0.0)
        verdicts.append(est.update_yaw_rate(t - late_s, yaw_rate_radps + ramp_radps2 * 0.01 * k,
                                            SPEED_MPS, 0.0))
    return verdicts


SOFT = EstimatorParams(soft_gate_after=3)
#: a filter sure of its model (small process noise): a run beyond the gate stays beyond it
CONFIDENT = EstimatorParams(process_noise_bound=(1e-4, 1e-4, 1e-4, 1e-4))


def test_a_run_beyond_the_gate_is_fused_on_its_edge_after_soft_gate_after():
    """A yaw rate that runs away from the model (the tyres at their limit) in a filter sure of
    its model, 5 to 10 sigmas off: the hard gate locks it out, the soft one refuses the first
    three and then fuses the rest on the gate's edge (the closed loop at the friction limit is
    test_lookahead's)."""
    hard, soft = started(CONFIDENT), started(replace(CONFIDENT, soft_gate_after=3))
    for est in (hard, soft):
        verdicts = _yaw_rate_run(est, 0.015, 30, ramp_radps2=0.05)
        assert verdicts[:3] == [Verdict.GATED] * 3
    assert hard.snapshot().yaw_rate.gated == 30
    snap = soft.snapshot()
    assert snap.yaw_rate.gated == 3 and snap.yaw_rate.softened == 27
    assert snap.yaw_rate.consecutive_gated == 30   # the run goes on while it is on the edge
    assert soft.state()[3] > hard.state()[3]       # de_psi gone toward the gyro
    # once the yaw rate agrees with the estimate again it is fused as usual and ends the run
    assert _yaw_rate_run(soft, float(soft.state()[3]), 1) == [Verdict.ACCEPTED]
    assert soft.snapshot().yaw_rate.consecutive_gated == 0


def test_a_measurement_on_the_edge_steps_less_than_one_on_the_gate():
    """On the edge, S is scaled by NIS / threshold: the estimate steps by P threshold /
    innovation, less than for an innovation exactly on the gate, and its variance shrinks
    less than for one within."""
    est = started(SOFT)
    _yaw_rate_run(est, 0.1, 3)
    t = est.time_s + 0.01
    est.predict_to(t, SPEED_MPS, 0.0, 0.0)
    predicted, P = est.estimate()
    assert est.update_yaw_rate(t, 0.1, SPEED_MPS, 0.0) is Verdict.ACCEPTED
    after = est.state()
    R = est.params.yaw_rate_std_radps**2
    S = P[3, 3] + R
    threshold = chi2.ppf(est.params.gate_probability, 1)
    innovation = 0.1 - predicted[3]
    assert innovation > math.sqrt(threshold * S)   # beyond the gate
    step = after[3] - predicted[3]
    assert step == pytest.approx(P[3, 3] * threshold / innovation, rel=1e-9)
    assert 0.0 < step < P[3, 3] / S * math.sqrt(threshold * S)
    within = P[3, 3] - P[3, 3] ** 2 / S           # the variance after one within the gate
    assert within < est.estimate()[1][3, 3] < P[3, 3]


@pytest.mark.parametrize("spike", [1, 2, 3])
def test_a_short_spike_is_still_refused_with_the_soft_gate(spike):
    """Up to soft_gate_after samples beyond the gate are outliers: refused, the filter as if
    they had never come."""
    soft, predicted = started(SOFT), started(SOFT)
    t0 = soft.time_s
    assert _yaw_rate_run(soft, 0.5, spike, t0) == [Verdict.GATED] * spike
    predicted.predict_to(t0 + 0.01 * spike, SPEED_MPS, 0.0, 0.0)
    np.testing.assert_allclose(soft.estimate()[0], predicted.estimate()[0])
    assert soft.snapshot().yaw_rate.softened == 0


def test_a_late_run_beyond_the_gate_is_fused_on_its_edge_too():
    """The replay path (each measurement 5 ms old) softens as the current one does."""
    est = started(replace(CONFIDENT, soft_gate_after=3))
    verdicts = _yaw_rate_run(est, 0.015, 10, late_s=0.005, ramp_radps2=0.05)
    assert verdicts[:3] == [Verdict.GATED] * 3 and verdicts[3:] == [Verdict.ACCEPTED] * 7
    assert est.snapshot().yaw_rate.softened == 7


@pytest.mark.parametrize("heading", [0.01, None])
def test_the_pose_is_never_softened(heading):
    """A localisation that jumped is refused (and restarts the filter after its run), never
    dragged in on the gate's edge (the pose's row alone as much as both)."""
    est = started(SOFT)
    for _ in range(5):
        t = est.time_s + 0.02
        est.predict_to(t, SPEED_MPS, 0.0, 0.0)
        assert est.update_pose(t, 2.1, heading) is Verdict.GATED
    snap = est.snapshot()
    assert snap.pose.softened == 0 and snap.pose.gated == 5


def test_the_accelerometer_is_never_softened():
    """A stuck accelerometer has no plausibility check that would end its run: whatever it
    reads beyond the gate is refused, never fused on the gate's edge (the tubesteer filter,
    which fuses it)."""
    params = replace(EstimatorParams(disturbance_state=True, bank_state=True),
                     soft_gate_after=3)
    est = started(params)
    verdicts = []
    for k in range(1, 51):
        t = est.time_s + 0.01
        est.predict_to(t, SPEED_MPS, 0.0, 0.0)
        verdicts.append(est.update_lateral_acceleration(t, 8.0, SPEED_MPS, 0.0, 0.0))
        if k % 2 == 0:
            est.update_pose(t, 0.1, 0.01)
    snap = est.snapshot()
    assert Verdict.GATED in verdicts
    assert snap.lateral_acceleration.softened == 0


def test_beyond_ten_sigmas_the_soft_gate_refuses():
    """A yaw rate 100 thresholds beyond the gate is an outlier or a gyro gone wrong, never the
    model's error: refused in a soft run too."""
    est = started(replace(CONFIDENT, soft_gate_after=3))
    verdicts = _yaw_rate_run(est, 1.0, 10)
    assert verdicts == [Verdict.GATED] * 10
    assert est.snapshot().yaw_rate.softened == 0


def test_a_new_estimate_starts_no_run_beyond_the_gate():
    """After the filter restarts, the spike protection holds again from the first sample."""
    est = started(replace(CONFIDENT, soft_gate_after=3))
    _yaw_rate_run(est, 0.015, 10, ramp_radps2=0.05)
    assert est.snapshot().yaw_rate.consecutive_gated == 10
    est.reset()
    est.predict_to(est_time := 10.0, SPEED_MPS, 0.0, 0.0)
    est.update_pose(est_time, 0.1, 0.01)
    assert est.snapshot().yaw_rate.consecutive_gated == 0


def test_heading_error_off_by_two_pi_is_the_same_angle():
    wrapped, plain = twins()
    t = wrapped.time_s + 0.02
    assert wrapped.update_pose(t, 0.1, 0.01 + 2.0 * math.pi) is Verdict.ACCEPTED
    assert plain.update_pose(t, 0.1, 0.01) is Verdict.ACCEPTED
    np.testing.assert_allclose(wrapped.snapshot().state, plain.snapshot().state, atol=1e-12)


def test_dropped_measurements_only_widen_the_covariance():
    est = started()
    previous = est.snapshot().covariance
    for k in range(1, 26):
        assert est.predict_to(est.time_s + 0.02, SPEED_MPS, 0.0, 0.0) is Verdict.ACCEPTED
        current = est.snapshot().covariance
        assert np.trace(current) > np.trace(previous)
        growth = np.linalg.eigvalsh(current - previous)
        assert growth.min() >= -1e-9 * np.trace(current), f"step {k}: P shrank"
        previous = current


def test_a_pose_with_one_row_updates_only_what_it_measures():
    est = started()
    t = est.time_s + 0.02
    assert est.update_pose(t, e_y_m=0.12) is Verdict.ACCEPTED
    snap = est.snapshot()
    assert snap.pose.last_nis_dof == 1
    assert snap.lateral_error_m > 0.1


def test_a_late_measurement_gives_the_in_order_result():
    """The node predicts to its tick, then drains frames stamped a little earlier."""
    in_order, late = twins()
    t = in_order.time_s + 0.02
    in_order.predict_to(t, SPEED_MPS, 0.0, 0.001)
    in_order.update_pose(t, 0.13, 0.012)
    in_order.predict_to(t + 0.004, SPEED_MPS, 0.0, 0.001)
    in_order.update_yaw_rate(t + 0.004, 0.003, SPEED_MPS, 0.0)
    in_order.predict_to(t + 0.016, SPEED_MPS + 0.3, 0.002, 0.004)
    # The late filter predicted across t in one step, and on with other inputs.
    late.predict_to(t + 0.004, SPEED_MPS, 0.0, 0.001)
    late.predict_to(t + 0.016, SPEED_MPS + 0.3, 0.002, 0.004)
    assert late.update_pose(t, 0.13, 0.012) is Verdict.ACCEPTED
    assert late.update_yaw_rate(t + 0.004, 0.003, SPEED_MPS, 0.0) is Verdict.ACCEPTED
    a, b = in_order.snapshot(), late.snapshot()
    assert a.time_s == pytest.approx(b.time_s)
    np.testing.assert_allclose(b.state, a.state, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(b.covariance, a.covariance, rtol=1e-9, atol=1e-15)


def test_a_measurement_older_than_one_already_fused_is_refused():
    est = started()
    t = est.time_s + 0.02
    est.predict_to(t, SPEED_MPS, 0.0, 0.0)
    assert est.update_pose(t, 0.1, 0.01) is Verdict.ACCEPTED
    before = est.snapshot()
    assert est.update_yaw_rate(t - 0.005, 0.0, SPEED_MPS, 0.0) is Verdict.TOO_OLD
    after = est.snapshot()
    assert after.yaw_rate.too_old == 1
    np.testing.assert_array_equal(after.state, before.state)


def test_a_late_outlier_is_gated_and_leaves_the_filter_as_it_was():
    est = started()
    est.predict_to(est.time_s + 0.02, SPEED_MPS, 0.0, 0.0)
    before = est.snapshot()
    assert est.update_pose(before.time_s - 0.01, 2.1, 0.01) is Verdict.GATED
    after = est.snapshot()
    np.testing.assert_array_equal(after.state, before.state)
    np.testing.assert_array_equal(after.covariance, before.covariance)
    assert after.time_s == before.time_s
    # The kept predictions are intact: a good late pose is still fused.
    assert est.update_pose(before.time_s - 0.01, 0.1, 0.01) is Verdict.ACCEPTED


def test_a_lasting_pose_jump_restarts_the_filter_from_the_pose():
    est = started()
    limit = est.params.reinitialise_after_gated_poses
    t = est.time_s
    verdicts = []
    for _ in range(limit):
        t += 0.02
        est.predict_to(t, SPEED_MPS, 0.0, 0.0)
        verdicts.append(est.update_pose(t, 2.1, 0.01))
    assert verdicts[:-1] == [Verdict.GATED] * (limit - 1)
    assert verdicts[-1] is Verdict.REINITIALISED
    snap = est.snapshot()
    assert snap.lateral_error_m == pytest.approx(2.1)
    assert snap.gated_reinitialisations == 1 and snap.pose.consecutive_gated == 0
    assert est.update_pose(t + 0.02, 2.1, 0.01) is Verdict.ACCEPTED


def test_a_measurement_older_than_the_lag_window_is_refused():
    est = started()
    before = est.snapshot()
    t = before.time_s - est.params.max_measurement_lag_s - 0.01
    assert est.update_pose(t, 0.1, 0.01) is Verdict.TOO_OLD
    after = est.snapshot()
    assert after.pose.too_old == 1
    np.testing.assert_array_equal(after.state, before.state)
    assert est.predict_to(before.time_s - 0.02, SPEED_MPS, 0.0, 0.0) is Verdict.TOO_OLD
    np.testing.assert_array_equal(est.snapshot().state, before.state)


# ---- bad input --------------------------------------------------------------------------------

BAD = [math.nan, math.inf, -math.inf]


@pytest.mark.parametrize("bad", BAD)
def test_non_finite_inputs_are_refused_counted_and_leave_the_filter_alone(bad):
    est = started(EstimatorParams(disturbance_state=True))
    t = est.time_s + 0.01
    before = est.snapshot()
    calls = [
        ("inputs", lambda: est.predict_to(bad, SPEED_MPS, 0.0, 0.0)),
        ("inputs", lambda: est.predict_to(t, bad, 0.0, 0.0)),
        ("inputs", lambda: est.predict_to(t, SPEED_MPS, bad, 0.0)),
        ("inputs", lambda: est.predict_to(t, SPEED_MPS, 0.0, bad)),
        ("pose", lambda: est.update_pose(bad, 0.1, 0.01)),
        ("pose", lambda: est.update_pose(t, bad, 0.01)),
        ("pose", lambda: est.update_pose(t, 0.1, bad)),
        ("pose", lambda: est.update_pose(t, 0.1, 0.01, e_y_std_m=bad)),
        ("yaw_rate", lambda: est.update_yaw_rate(t, bad, SPEED_MPS, 0.0)),
        ("yaw_rate", lambda: est.update_yaw_rate(t, 0.0, bad, 0.0)),
        ("lateral_acceleration",
         lambda: est.update_lateral_acceleration(t, bad, SPEED_MPS, 0.0, 0.0)),
        ("lateral_acceleration",
         lambda: est.update_lateral_acceleration(t, 0.0, SPEED_MPS, 0.0, bad)),
    ]
    for _, call in calls:
        assert call() is Verdict.INVALID
    after = est.snapshot()
    np.testing.assert_array_equal(after.state, before.state)
    np.testing.assert_array_equal(after.covariance, before.covariance)
    assert after.time_s == before.time_s
    for kind in ("inputs", "pose", "yaw_rate", "lateral_acceleration"):
        expected = sum(1 for k, _ in calls if k == kind)
        assert getattr(after, kind).invalid == getattr(before, kind).invalid + expected
    # The filter still works.
    assert est.update_pose(t, 0.1, 0.01) is Verdict.ACCEPTED
    assert np.all(np.isfinite(est.snapshot().covariance))


@pytest.mark.parametrize("value", [None, "0.1", -1.0])
def test_malformed_pose_values_are_refused(value):
    est = started()
    t = est.time_s + 0.02
    if value is None:
        assert est.update_pose(t) is Verdict.INVALID  # nothing to fuse
    elif isinstance(value, str):
        assert est.update_pose(t, value, 0.01) is Verdict.INVALID
    else:
        assert est.update_pose(t, 0.1, 0.01, e_psi_std_rad=value) is Verdict.INVALID
    assert est.snapshot().pose.invalid == 1


@pytest.mark.parametrize("speed_mps", [-1.0, 100.5, 1e308])
def test_a_speed_outside_its_range_is_refused(speed_mps):
    est = started()
    t = est.time_s + 0.02
    assert est.predict_to(t, speed_mps, 0.0, 0.0) is Verdict.INVALID
    assert est.update_yaw_rate(t, 0.0, speed_mps, 0.0) is Verdict.INVALID
    assert est.update_lateral_acceleration(t, 0.0, speed_mps, 0.0, 0.0) is Verdict.INVALID


@pytest.mark.parametrize(("field", "value"), [
    ("pose_lateral_error_std_m", 0.0),
    ("yaw_rate_std_radps", math.nan),
    ("gate_probability", 1.0),
    ("process_noise_bound", (0.03, 0.01, 0.02)),
    ("disturbance_state", 1),
    ("discretisation", "rk4"),
    ("model_cache_entries", 0),
    ("reinitialise_after_gated_poses", -1),
    ("soft_gate_after", -1),
    ("soft_gate_after", True),
    ("lateral_acceleration_std_mps2", 1e200),
])
def test_bad_parameters_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        EstimatorParams(**{field: value})


# ---- lifecycle --------------------------------------------------------------------------------

def test_initialisation_from_the_first_full_pose_and_reset():
    est = ErrorStateEstimator(VEHICLE)
    assert est.predict_to(0.0, SPEED_MPS, 0.0, 0.0) is Verdict.NOT_READY
    assert est.update_yaw_rate(0.0, 0.0, SPEED_MPS, 0.0) is Verdict.NOT_READY
    assert est.update_pose(0.0, e_y_m=0.2) is Verdict.NOT_READY
    assert not est.snapshot().initialised
    assert np.all(np.isnan(est.snapshot().state))
    assert est.update_pose(0.01, 0.2, 0.05 + 2.0 * math.pi) is Verdict.ACCEPTED
    snap = est.snapshot()
    assert snap.initialised and snap.time_s == pytest.approx(0.01)
    np.testing.assert_allclose(snap.state, [0.2, 0.0, 0.05, 0.0])
    assert snap.lateral_error_std_m == pytest.approx(est.params.pose_lateral_error_std_m)
    assert snap.disturbance_mps2 is None
    est.reset()
    assert not est.snapshot().initialised and est.snapshot().resets == 1
    assert est.update_pose(5.0, -0.1, 0.0) is Verdict.ACCEPTED
    assert est.snapshot().lateral_error_m == pytest.approx(-0.1)
    assert est.snapshot().initialisations == 2


def test_a_long_gap_drops_the_estimate_until_the_next_pose():
    est = started()
    gap = est.params.max_prediction_gap_s + 0.5
    assert est.predict_to(est.time_s + gap, SPEED_MPS, 0.0, 0.0) is Verdict.NOT_READY
    snap = est.snapshot()
    assert not snap.initialised and snap.gap_resets == 1
    assert est.update_pose(20.0, 0.1, 0.01) is Verdict.ACCEPTED


def test_irregular_steps_reuse_the_discretised_model():
    """At one speed the model is discretised once, whatever the steps between events."""
    est = started()
    rng = np.random.default_rng(3)
    steps = rng.integers(1, 400, size=200)  # 0.1 ms .. 40 ms
    for n in steps:
        est.predict_to(est.time_s + n * est.params.dt_quantum_s, SPEED_MPS, 0.0, 0.0)
    assert est.snapshot().model_evaluations == 1
    # And a step composed from those pieces is the model's own discretisation of the interval.
    before = est.snapshot()
    est.predict_to(before.time_s + 0.0389, SPEED_MPS, CURVATURE_1PM, 0.01)
    after = est.snapshot()
    direct = error_state_transition(VEHICLE, est.params, SPEED_MPS, 0.0389)
    u = np.array([0.01, SPEED_MPS * CURVATURE_1PM])
    np.testing.assert_allclose(after.state, direct.F @ before.state + direct.B @ u,
                               rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(after.covariance,
                               direct.F @ before.covariance @ direct.F.T + direct.Q,
                               rtol=1e-10, atol=1e-15)


# ---- measurement models -----------------------------------------------------------------------

def test_lateral_acceleration_of_steady_cornering_is_vx_squared_kappa():
    """At the steady state the accelerometer reads Vx^2 kappa: no innovation, nothing moves."""
    model = error_model(VEHICLE, SPEED_MPS)
    ss = steady_state(model, CURVATURE_1PM)
    est = ErrorStateEstimator(VEHICLE)
    est.predict_to(0.0, SPEED_MPS, CURVATURE_1PM, ss.steering_rad)
    est.update_pose(0.0, 0.0, ss.heading_error_rad)
    a_y = SPEED_MPS**2 * CURVATURE_1PM
    assert est.update_lateral_acceleration(0.0, a_y, SPEED_MPS, CURVATURE_1PM,
                                           ss.steering_rad) is Verdict.ACCEPTED
    snap = est.snapshot()
    assert snap.lateral_acceleration.last_nis == pytest.approx(0.0, abs=1e-18)
    np.testing.assert_allclose(snap.state, ss.state, atol=1e-12)


def test_yaw_rate_measures_the_heading_error_rate():
    """de_psi = r - Vx kappa: a yaw rate 0.02 rad/s above the path's is a heading error rate."""
    est = started()
    for _ in range(30):
        t = est.time_s + 0.01
        est.predict_to(t, SPEED_MPS, CURVATURE_1PM, 0.0)
        est.update_yaw_rate(t, SPEED_MPS * CURVATURE_1PM + 0.02, SPEED_MPS, CURVATURE_1PM)
    assert est.snapshot().state[3] == pytest.approx(0.02, abs=0.003)


# ---- offset-free estimation -------------------------------------------------------------------

def test_disturbance_steady_state_balances_the_disturbance():
    model = error_model(VEHICLE, SPEED_MPS)
    same = disturbance_steady_state(model, CURVATURE_1PM, 0.0)
    ref = steady_state(model, CURVATURE_1PM)
    assert same.steering_rad == pytest.approx(ref.steering_rad)
    assert same.heading_error_rad == pytest.approx(ref.heading_error_rad)
    ss = disturbance_steady_state(model, CURVATURE_1PM, BANK_MPS2)
    dx = (model.A @ ss.state + model.B1 * ss.steering_rad
          + model.B2 * SPEED_MPS * CURVATURE_1PM + np.array([0.0, BANK_MPS2, 0.0, 0.0]))
    np.testing.assert_allclose(dx, 0.0, atol=1e-12)
    assert ss.steering_rad != pytest.approx(ref.steering_rad)


def test_the_augmented_model_meets_the_offset_free_rank_condition():
    """Pannocchia and Rawlings 2003: rank [[I - A, -Bd], [C, Cd]] = n + nd."""
    params = EstimatorParams(disturbance_state=True)
    tr = error_state_transition(VEHICLE, params, SPEED_MPS, 0.02)
    A, Bd = tr.F[:4, :4], tr.F[:4, 4:]
    C = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])  # pose and yaw rate
    M = np.block([[np.eye(4) - A, -Bd], [C, np.zeros((3, 1))]])
    assert np.linalg.matrix_rank(M) == 5


@pytest.mark.parametrize("use_lateral_acceleration", [True, False], ids=["with_ay", "no_ay"])
def test_a_road_bank_is_estimated_and_compensated_by_the_offset_free_filter(
        use_lateral_acceleration):
    last = slice(-150, None)  # the last 3 s of 10 s
    results = {}
    for disturbance_state in (False, True):
        params = EstimatorParams(disturbance_state=disturbance_state)
        run = simulate(params, np.random.default_rng(7), duration_s=10.0,
                       disturbance_mps2=BANK_MPS2, feedback_on_estimate=True,
                       truth_noise_scale=0.2,
                       use_lateral_acceleration=use_lateral_acceleration)
        results[disturbance_state] = run
    aug, plain = results[True], results[False]
    d_hat = aug.estimate[last, 4]
    assert abs(d_hat.mean() - BANK_MPS2) < 0.1 * BANK_MPS2
    # The plain filter's estimate carries a steady bias in the lateral speed, the augmented not.
    plain_bias = (plain.estimate[last, :4] - plain.truth[last]).mean(axis=0)
    aug_bias = (aug.estimate[last, :4] - aug.truth[last]).mean(axis=0)
    assert abs(plain_bias[1]) > 3.0 * abs(aug_bias[1])
    # And the closed loop: a steady lateral offset with the plain filter, none with the other.
    plain_offset = plain.truth[last, 0].mean()
    aug_offset = aug.truth[last, 0].mean()
    assert abs(plain_offset) > 0.04
    assert abs(aug_offset) < 0.3 * abs(plain_offset)
    # The augmented model explains every pose; the plain one, told by the accelerometer that the
    # tyres do not push the car sideways, cannot, and rejects poses until it restarts.
    assert aug.final.pose.gated == 0 and aug.final.gated_reinitialisations == 0
    if use_lateral_acceleration:
        assert plain.final.gated_reinitialisations > 0


def test_snapshot_reports_the_disturbance_and_its_spread():
    est = started(EstimatorParams(disturbance_state=True))
    snap = est.snapshot()
    assert snap.disturbance_mps2 is not None
    assert 0.0 < snap.disturbance_std_mps2 < EstimatorParams().disturbance_initial_std_mps2
    assert snap.state.shape == (5,) and snap.error_state.shape == (4,)
    assert snap.error_covariance.shape == (4, 4)
    with pytest.raises(ValueError):
        snap.state[0] = 1.0  # read-only: the node and the log cannot corrupt the filter


def test_the_accelerometer_sees_a_force_like_disturbance_when_told_so():
    """A wrong mass shows in the accelerometer; with that option d_hat follows it too."""
    params = replace(EstimatorParams(disturbance_state=True), accelerometer_sees_disturbance=True)
    est = ErrorStateEstimator(VEHICLE, params)
    est.predict_to(0.0, SPEED_MPS, 0.0, 0.0)
    est.update_pose(0.0, 0.0, 0.0)
    d = 0.8
    x = np.zeros(4)
    step = truth_step(SPEED_MPS, 0.01, params)
    for k in range(1, 300):
        t = k * 0.01
        x = step.F @ x + step.G * d
        est.predict_to(t, SPEED_MPS, 0.0, 0.0)
        est.update_yaw_rate(t, x[3], SPEED_MPS, 0.0)
        est.update_lateral_acceleration(t, lateral_acceleration(x, 0.0, SPEED_MPS, 0.0) + d,
                                        SPEED_MPS, 0.0, 0.0)
        if k % 2 == 0:
            est.update_pose(t, x[0], x[2])
    assert est.snapshot().disturbance_mps2 == pytest.approx(d, rel=0.05)


# ---- robustness -------------------------------------------------------------------------------

_values = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                    st.floats(-50.0, 50.0), st.sampled_from([1e308, -1e308, 1e154, 1e-300]),
                    st.none(), st.just("x"))
_steps = st.one_of(st.floats(-0.1, 0.3), st.sampled_from([1e300, -1e300, 5.0]))
_call = st.tuples(st.sampled_from(["predict", "pose", "yaw", "ay", "reset"]), _steps,
                  st.lists(_values, min_size=5, max_size=5))


@settings(max_examples=60, deadline=None)
@given(calls=st.lists(_call, max_size=40), disturbance_state=st.booleans())
def test_any_sequence_of_calls_never_raises_and_never_poisons_the_filter(calls,
                                                                        disturbance_state):
    """Finite absurd values, time jumps both ways, wrong types: a verdict, never an exception."""
    est = ErrorStateEstimator(VEHICLE, EstimatorParams(disturbance_state=disturbance_state))
    t = 0.0
    for kind, dt, v in calls:
        t = t + dt if math.isfinite(t + dt) else dt
        speed = abs(v[1]) if isinstance(v[1], float) else v[1]
        if kind == "predict":
            verdict = est.predict_to(t, speed, v[2], v[3])
        elif kind == "pose":
            verdict = est.update_pose(t, v[0], v[2], e_y_std_m=v[3], e_psi_std_rad=v[4])
        elif kind == "yaw":
            verdict = est.update_yaw_rate(t, v[0], speed, v[2])
        elif kind == "ay":
            verdict = est.update_lateral_acceleration(t, v[0], speed, v[2], v[3])
        else:
            est.reset()
            verdict = Verdict.NOT_READY
        assert isinstance(verdict, Verdict)
        snap = est.snapshot()
        if snap.initialised:
            assert np.all(np.isfinite(snap.state)) and np.all(np.isfinite(snap.covariance))
            assert np.all(np.linalg.eigvalsh(snap.covariance) > 0.0)


@pytest.mark.parametrize("huge", [1e200, -1e300, 1e308])
def test_an_absurd_but_finite_measurement_is_gated_not_raised(huge):
    """The yaw rate and the pose are gated in floats: a value whose square overflows is
    refused like any outlier, and the filter is left as it was."""
    est = started()
    t = est.time_s + 0.01
    est.predict_to(t, SPEED_MPS, 0.0, 0.0)
    before = est.estimate()
    assert est.update_yaw_rate(t, huge, SPEED_MPS, 0.0) is Verdict.GATED
    assert est.update_pose(t, huge, 0.0) is Verdict.GATED
    assert est.update_pose(t, huge, None) is Verdict.GATED
    after = est.estimate()
    np.testing.assert_array_equal(after[0], before[0])
    np.testing.assert_array_equal(after[1], before[1])


def test_the_cycle_accessors_agree_with_the_snapshot():
    est = started()
    state, covariance = est.estimate()
    snap = est.snapshot()
    np.testing.assert_array_equal(state, snap.state)
    np.testing.assert_array_equal(covariance, snap.covariance)
    assert est.lateral_error_m == snap.lateral_error_m
    state[0] = 99.0  # a copy: the caller cannot reach into the filter
    assert est.lateral_error_m == snap.lateral_error_m
    fresh = ErrorStateEstimator(VEHICLE)
    assert math.isnan(fresh.lateral_error_m) and np.all(np.isnan(fresh.estimate()[0]))


def test_the_closed_form_update_and_gate_are_the_textbook_ones():
    """The 2x2 inverse (filterpy's inv hook) and the NIS gate in closed form, against numpy."""
    est = started()
    x0 = est.estimate()[0]
    t = est.time_s + 0.02
    est.predict_to(t, SPEED_MPS, 0.0, 0.0)
    x_prior, P_prior = est.estimate()
    z = np.array([0.13, 0.008])
    assert est.update_pose(t, *z, e_y_std_m=0.05, e_psi_std_rad=0.004) is Verdict.ACCEPTED
    H = np.zeros((2, x0.size))
    H[0, 0] = H[1, 2] = 1.0
    R = np.diag([0.05**2, 0.004**2])
    S = H @ P_prior @ H.T + R
    v = z - H @ x_prior
    K = P_prior @ H.T @ np.linalg.inv(S)
    I_KH = np.eye(x0.size) - K @ H
    x_post, P_post = est.estimate()
    np.testing.assert_allclose(x_post, x_prior + K @ v, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(P_post, I_KH @ P_prior @ I_KH.T + K @ R @ K.T, rtol=1e-9,
                               atol=1e-16)
    assert est.snapshot().pose.last_nis == pytest.approx(float(v @ np.linalg.solve(S, v)),
                                                         rel=1e-10)


# ---- the update itself, bit for bit, and numerical faults ---------------------------------------

def _reference_inverse(S: np.ndarray) -> np.ndarray:
    """The closed-form S^-1 as numpy arrays and scalars compute it (the estimator's 2x2 hook works
    it out in Python floats instead: the same IEEE operations)."""
    if S.shape == (1, 1):
        return 1.0 / S
    a, b, c, d = S[0, 0], S[0, 1], S[1, 0], S[1, 1]
    return np.array([[d, -b], [-c, a]]) / (a * d - b * c)


def _wrap(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


@pytest.mark.parametrize("kind", ["pose", "e_y only", "e_psi only", "yaw rate"])
def test_an_update_is_filterpy_s_own_bit_for_bit(kind):
    """The estimator's update of unit rows (floats, reused arrays, R set on the filter, R reused
    while the stds stay) against a plain filterpy update of the same prior, fed H x + innovation
    as the estimator documents: the same x, and P the same up to 0.5 (P + P'), in every bit.
    The stds change and come back, so a stale R or S^-1 would show."""
    est = started()
    n = est.params.state_dim
    rows = {"pose": (0, 2), "e_y only": (0,), "e_psi only": (2,), "yaw rate": (3,)}[kind]
    stds = [(0.05, 0.004), (0.02, 0.002), (0.02, 0.002), (0.05, 0.004)]
    for k, (std_ey, std_epsi) in enumerate(stds):
        t = est.time_s + 0.02
        est.predict_to(t, SPEED_MPS, 0.0, 0.0)
        x_prior, P_prior = est.estimate()
        measured = {0: 0.1 + 0.01 * k, 2: 0.01 - 0.002 * k + 2.0 * math.pi, 3: 0.001 * k}
        variance = {0: std_ey * std_ey, 2: std_epsi * std_epsi,
                    3: est.params.yaw_rate_std_radps**2}
        if kind == "yaw rate":
            verdict = est.update_yaw_rate(t, measured[3], SPEED_MPS, 0.0)
        else:
            verdict = est.update_pose(t, measured[0] if 0 in rows else None,
                                      measured[2] if 2 in rows else None,
                                      e_y_std_m=std_ey, e_psi_std_rad=std_epsi)
        assert verdict is Verdict.ACCEPTED
        reference = KalmanFilter(dim_x=n, dim_z=len(rows))
        reference.x, reference.P = x_prior[:, None].copy(), P_prior.copy()
        reference.inv = _reference_inverse
        H = np.zeros((len(rows), n))
        z = np.zeros((len(rows), 1))
        for m, r in enumerate(rows):
            H[m, r] = 1.0
            v = measured[r] - x_prior[r]
            z[m, 0] = x_prior[r] + (_wrap(v) if r == 2 else v)
        reference.update(z, R=np.diag([variance[r] for r in rows]), H=H)
        x_post, P_post = est.estimate()
        np.testing.assert_array_equal(x_post, reference.x[:, 0])
        np.testing.assert_array_equal(P_post, 0.5 * (reference.P + reference.P.T))


def test_the_2x2_inverse_is_the_array_formula_and_a_singular_s_does_not_raise():
    est = started()
    inverse = est._kf.inv  # the hook filterpy's update calls for S^-1
    rng = np.random.default_rng(4)
    for _ in range(20):
        S = rng.normal(size=(2, 2)) + 3.0 * np.eye(2)  # not symmetric: b and c tell apart
        np.testing.assert_array_equal(inverse(S), _reference_inverse(S))
    with np.errstate(all="ignore"):  # as the estimator's calls run
        singular = inverse(np.array([[1.0, 2.0], [2.0, 4.0]]))
        expected = _reference_inverse(np.array([[1.0, 2.0], [2.0, 4.0]]))
    np.testing.assert_array_equal(singular, expected)  # inf and NaN, not ZeroDivisionError
    assert not np.all(np.isfinite(singular))


def test_filterpy_binds_new_arrays_to_x_and_p_instead_of_writing_into_them():
    """The estimator keeps the x and P arrays themselves (no copies) as the point to restore
    when an update or a prediction comes out non-finite: right only while filterpy's predict
    and update bind new arrays and leave the old ones as they were."""
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x, kf.P = np.array([[1.0], [2.0]]), np.array([[2.0, 0.5], [0.5, 1.0]])
    steps = [lambda: kf.predict(F=np.array([[1.0, 0.1], [0.0, 1.0]]), Q=0.1 * np.eye(2)),
             lambda: kf.update(np.array([[3.0]]), R=np.array([[0.5]]),
                               H=np.array([[1.0, 0.0]]))]
    for step in steps:
        x, P = kf.x, kf.P
        x_values, P_values = x.copy(), P.copy()
        step()
        assert kf.x is not x and kf.P is not P
        np.testing.assert_array_equal(x, x_values)
        np.testing.assert_array_equal(P, P_values)


@pytest.mark.parametrize("kind", ["pose", "e_y only", "yaw rate", "lateral acceleration",
                                  "late pose"])
def test_a_non_finite_update_is_undone_exactly(kind, monkeypatch):
    """filterpy's own update made to produce NaN (an S^-1 of NaN through its inv hook): the
    call is refused as INVALID and counted, and the filter is exactly as it was before."""
    est = started()
    t = est.time_s + 0.02
    assert est.predict_to(t, SPEED_MPS, 0.0, 0.0) is Verdict.ACCEPTED
    if kind == "late pose":
        assert est.predict_to(t + 0.01, SPEED_MPS, 0.0, 0.0) is Verdict.ACCEPTED
    before = est.snapshot()
    state, _ = est.estimate()
    monkeypatch.setattr(est._kf, "inv", lambda S: np.full(S.shape, np.nan))
    if kind == "pose" or kind == "late pose":
        tally = "pose"
        verdict = est.update_pose(t, 0.1, 0.01)
    elif kind == "e_y only":
        tally = "pose"
        verdict = est.update_pose(t, 0.1)
    elif kind == "yaw rate":
        tally = "yaw_rate"
        verdict = est.update_yaw_rate(t, 0.0, SPEED_MPS, 0.0)
    else:
        tally = "lateral_acceleration"
        a_y = lateral_acceleration(state[:4], 0.0, SPEED_MPS, 0.0)
        verdict = est.update_lateral_acceleration(t, a_y, SPEED_MPS, 0.0, 0.0)
    assert verdict is Verdict.INVALID
    after = est.snapshot()
    np.testing.assert_array_equal(after.state, before.state)
    np.testing.assert_array_equal(after.covariance, before.covariance)
    assert after.time_s == before.time_s
    assert after.numerical_faults == before.numerical_faults + 1
    assert getattr(after, tally).invalid == getattr(before, tally).invalid + 1
    monkeypatch.undo()
    assert est.update_pose(t, 0.1, 0.01) is Verdict.ACCEPTED  # and the filter goes on


def test_a_state_that_turned_non_finite_starts_again_from_the_next_pose():
    """Nothing finite to restore (the state itself went NaN, as a bit flip would): the step is
    refused, counted, and the filter is no longer initialised, so the next full pose starts it
    again instead of every later step restoring the same NaN."""
    est = started()
    t = est.time_s + 0.02
    est._kf.x[:] = np.nan
    before = est.snapshot().numerical_faults
    assert est.predict_to(t, SPEED_MPS, 0.0, 0.0) is Verdict.INVALID
    assert not est.initialised
    assert est.snapshot().numerical_faults == before + 1
    assert est.update_pose(t, 0.1, 0.01) is Verdict.ACCEPTED
    assert est.initialised and np.isfinite(est.state()).all()


def test_a_prediction_that_overflows_is_undone_exactly():
    est = started()
    t = est.time_s + 0.02
    before = est.snapshot()
    # 1e308 rad of steering: B u overflows to inf within the step
    assert est.predict_to(t, SPEED_MPS, 0.0, 1e308) is Verdict.INVALID
    after = est.snapshot()
    np.testing.assert_array_equal(after.state, before.state)
    np.testing.assert_array_equal(after.covariance, before.covariance)
    assert after.time_s == before.time_s
    assert after.numerical_faults == before.numerical_faults + 1
    assert after.inputs.invalid == before.inputs.invalid + 1
    assert est.predict_to(t, SPEED_MPS, 0.0, 0.0) is Verdict.ACCEPTED


def test_bank_and_tyre_disturbances_are_told_apart_by_the_accelerometer() -> None:
    """A bank (gravity the accelerometer does not feel) and a tyre-force error (which it does)
    push the car alike; with both states and LatAccel fused the filter finds each."""
    from controller.law.estimator_model import error_state_transition
    from controller.law.model import error_model

    params = EstimatorParams(disturbance_state=True, bank_state=True)
    vehicle = VehicleParams()
    speed, kappa, steer, dt = 20.0, 0.002, 0.01, 0.01
    tr = error_state_transition(vehicle, params, speed, dt)
    model = error_model(vehicle, speed)
    truth = np.zeros(6)
    truth[4], truth[5] = -0.4, -0.98  # tyres short by 0.4 m/s^2, a bank of tan 0.1
    est = ErrorStateEstimator(vehicle, params)
    est.update_pose(0.0, 0.0, 0.0)
    for i in range(1, 301):
        t = i * dt
        truth = tr.F @ truth + (tr.B @ np.array([[steer], [speed * kappa]]))[:, 0]
        est.predict_to(t, speed, kappa, steer)
        est.update_pose(t, truth[0], truth[2])
        est.update_yaw_rate(t, truth[3] + speed * kappa, speed, kappa)
        accel = (model.A[1] @ truth[:4] + model.B1[1] * steer
                 + (model.B2[1] + speed) * speed * kappa + truth[4])
        est.update_lateral_acceleration(t, accel, speed, kappa, steer)
    snap = est.snapshot()
    assert snap.disturbance_mps2 == pytest.approx(-0.4, abs=0.1)
    assert snap.bank_mps2 == pytest.approx(-0.98, abs=0.15)


def test_a_new_model_car_starts_the_tyre_disturbance_over_and_keeps_the_bank() -> None:
    """The law's model moves to the car it has learnt: the filter models that car from then
    on, its tyre disturbance (the old model's miss) starts at zero, the bank's state stays,
    and a measurement from before the change is no longer fused late."""
    from controller.law.model import with_understeer_gradient

    params = EstimatorParams(disturbance_state=True, bank_state=True)
    vehicle = VehicleParams()
    speed, kappa, steer, dt = 20.0, 0.002, 0.01, 0.01
    est = ErrorStateEstimator(vehicle, params)
    est.update_pose(0.0, 0.0, 0.0)
    for i in range(1, 101):  # a run that leaves both disturbances away from zero
        t = i * dt
        est.predict_to(t, speed, kappa, steer)
        est.update_pose(t, 0.002 * i, 0.0)
        est.update_lateral_acceleration(t, 1.5, speed, kappa, steer)
    before = est.snapshot()
    assert abs(before.disturbance_mps2) > 0.1 and abs(before.bank_mps2) > 0.01
    neutral = with_understeer_gradient(vehicle, 0.0)
    est.set_vehicle(neutral, 0.8 * steer)
    after = est.snapshot()
    assert est.vehicle == neutral
    assert after.disturbance_mps2 == 0.0
    assert after.bank_mps2 == before.bank_mps2
    np.testing.assert_array_equal(after.state[:4], before.state[:4])
    t = est.time_s
    # a pose between the last one fused and now would be fused late, by replay, but for the
    # change: the replay would mix the two cars
    est.predict_to(t + 3 * dt, speed, kappa, 0.8 * steer)
    twin = ErrorStateEstimator(vehicle, params)
    twin.update_pose(0.0, 0.0, 0.0)
    assert twin.predict_to(0.03, speed, kappa, steer) is Verdict.ACCEPTED
    assert twin.update_pose(0.02, 0.0, 0.0) is Verdict.ACCEPTED  # late, replayed: fused
    est.set_vehicle(neutral, 0.8 * steer)
    assert est.update_pose(t + dt, 0.2, 0.0) is Verdict.TOO_OLD
    t = est.time_s
    # the prediction from here on is the neutral car's, with the wheel angle held as given
    x0 = est.state()
    est.predict_to(t + dt, speed, kappa, 0.8 * steer)
    expected = error_state_transition(neutral, params, speed, dt)
    np.testing.assert_allclose(
        est.state(), expected.F @ x0 + expected.B @ np.array([0.8 * steer, speed * kappa]),
        rtol=1e-9, atol=1e-12)


def test_bank_state_needs_the_disturbance_state() -> None:
    with pytest.raises(ValueError, match="bank_state"):
        EstimatorParams(bank_state=True)
    assert EstimatorParams(disturbance_state=True, bank_state=True).state_dim == 6


YAW_ACCELERATION = EstimatorParams(road_yaw_acceleration=True)


def test_with_the_road_yaw_acceleration_the_heading_rate_takes_the_road_s_change() -> None:
    """de_psi is the car's yaw rate less the road's: where the road's yaw rate Vx kappa
    changes, the car's carries on and de_psi takes the change with the opposite sign."""
    paper, ramps = started(), started(YAW_ACCELERATION)
    t = paper.time_s + 0.02
    for est in (paper, ramps):
        assert est.predict_to(t, SPEED_MPS, CURVATURE_1PM, 0.0) is Verdict.ACCEPTED
    # both predicted the same 20 ms with the same inputs; only the jump tells them apart
    gap = paper.snapshot().state[3] - ramps.snapshot().state[3]
    assert gap > 0.0
    # the jump enters at the step's start and the step carries it on as any de_psi
    F = error_state_transition(VEHICLE, YAW_ACCELERATION, SPEED_MPS, 0.02).F
    assert gap == pytest.approx(F[3, 3] * SPEED_MPS * CURVATURE_1PM, rel=1e-6)
    # the road's yaw rate held: no second jump, the gap only carried on
    for est in (paper, ramps):
        est.predict_to(t + 0.02, SPEED_MPS, CURVATURE_1PM, 0.0)
    jump = np.zeros(F.shape[0])
    jump[3] = SPEED_MPS * CURVATURE_1PM
    np.testing.assert_allclose(paper.snapshot().state - ramps.snapshot().state, F @ F @ jump,
                               rtol=1e-6, atol=1e-12)


def test_with_the_road_yaw_acceleration_a_late_measurement_gives_the_in_order_result() -> None:
    """A late fusion rewinds into the step that took the jump: replayed, it takes it once."""
    in_order, late = twins(YAW_ACCELERATION)
    t = in_order.time_s + 0.02
    in_order.predict_to(t - 0.01, SPEED_MPS, CURVATURE_1PM, 0.001)
    in_order.update_pose(t - 0.01, 0.13, 0.012)
    in_order.predict_to(t, SPEED_MPS, CURVATURE_1PM, 0.001)
    in_order.predict_to(t + 0.016, SPEED_MPS + 0.3, 2 * CURVATURE_1PM, 0.004)
    late.predict_to(t, SPEED_MPS, CURVATURE_1PM, 0.001)
    late.predict_to(t + 0.016, SPEED_MPS + 0.3, 2 * CURVATURE_1PM, 0.004)
    assert late.update_pose(t - 0.01, 0.13, 0.012) is Verdict.ACCEPTED
    a, b = in_order.snapshot(), late.snapshot()
    np.testing.assert_allclose(b.state, a.state, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(b.covariance, a.covariance, rtol=1e-9, atol=1e-15)


def test_with_the_road_yaw_acceleration_a_late_measurement_at_a_step_s_start_comes_first():
    """A measurement stamped at the very start of a step whose curvature changed is fused
    before that step's jump, as it would have been in order."""
    in_order, late = twins(YAW_ACCELERATION)
    t = in_order.time_s + 0.02
    in_order.predict_to(t, SPEED_MPS, CURVATURE_1PM, 0.001)
    # a gyro reading 0.002 rad/s above the filter's (within its gate)
    yaw_rate = in_order.snapshot().state[3] + SPEED_MPS * CURVATURE_1PM + 0.002
    assert in_order.update_yaw_rate(t, yaw_rate, SPEED_MPS, CURVATURE_1PM) is Verdict.ACCEPTED
    in_order.predict_to(t + 0.02, SPEED_MPS, 3 * CURVATURE_1PM, 0.004)
    late.predict_to(t, SPEED_MPS, CURVATURE_1PM, 0.001)
    late.predict_to(t + 0.02, SPEED_MPS, 3 * CURVATURE_1PM, 0.004)
    assert late.update_yaw_rate(t, yaw_rate, SPEED_MPS, CURVATURE_1PM) is Verdict.ACCEPTED
    a, b = in_order.snapshot(), late.snapshot()
    np.testing.assert_allclose(b.state, a.state, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(b.covariance, a.covariance, rtol=1e-9, atol=1e-15)


def test_with_the_road_yaw_acceleration_a_new_estimate_starts_from_the_road_it_meets():
    """After a reset the first pose starts de_psi relative to the road there: the curvature
    the filter held before is not a change the new estimate takes."""
    before = started(YAW_ACCELERATION)
    before.predict_to(before.time_s + 0.02, SPEED_MPS, CURVATURE_1PM, 0.0)
    before.reset()
    fresh = ErrorStateEstimator(VEHICLE, YAW_ACCELERATION)
    for est in (before, fresh):
        est.predict_to(2.0, SPEED_MPS, 0.0, 0.0)
        assert est.update_pose(2.0, 0.1, 0.01) is Verdict.REINITIALISED or est.initialised
        est.predict_to(2.02, SPEED_MPS, 2 * CURVATURE_1PM, 0.0)
    np.testing.assert_allclose(before.snapshot().state, fresh.snapshot().state, atol=1e-12)


def test_with_the_road_yaw_acceleration_an_undone_prediction_leaves_the_road_as_it_was():
    """A prediction undone (it overflowed) takes no road yaw rate with it: the next one takes
    the whole change."""
    undone, plain = twins(YAW_ACCELERATION)
    t = undone.time_s + 0.02
    # finite but absurd: the prediction overflows and is undone
    assert undone.predict_to(t, SPEED_MPS, CURVATURE_1PM, 1.7e308) is Verdict.INVALID
    for est in (undone, plain):
        assert est.predict_to(t, SPEED_MPS, CURVATURE_1PM, 0.0) is Verdict.ACCEPTED
    np.testing.assert_allclose(undone.snapshot().state, plain.snapshot().state, atol=1e-12)
