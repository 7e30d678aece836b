"""The parameters of the error-state Kalman filter (controller.law.estimator): EstimatorParams.

Also the value checks the filter and its model share (:func:`is_real`, :func:`all_finite`,
:func:`pose_arguments_ok`, :func:`finite_sum`).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, fields

import numpy as np

from controller.law.disturbance import TABLE1_HALFWIDTH

ERROR_STATE_DIM = 4
#: the longest pose latency a filter takes [s]: the emulator's, and a localisation slower than
#: this is not one to steer by
MAX_POSE_LATENCY_S = 0.5


@dataclass(frozen=True)
class EstimatorParams:
    """Noise model, gate and bookkeeping of :class:`ErrorStateEstimator`.

    Measurement noise (one standard deviation, white, Gaussian as far as the filter assumes):

    * ``pose_lateral_error_std_m``: the pose frames have 1 cm resolution (quantisation std
      0.01/sqrt(12) = 2.9 mm) and localisation adds noise of a few cm: 3 cm.
    * ``pose_heading_error_std_rad``: localisation heading noise, about 0.17 deg; the frame's
      resolution (0.0001 rad) is negligible beside it.
    * ``yaw_rate_std_radps``: MEMS gyro noise at 100 Hz, about 0.17 deg/s.
    * ``lateral_acceleration_std_mps2``: accelerometer noise plus body vibration and roll.
    * ``pose_lateral_error_min_std_m``, ``pose_heading_error_min_std_rad``: floors under a
      per-frame standard deviation passed to :meth:`ErrorStateEstimator.update_pose` (the
      PoseStdDev fields can read 0, below their resolution): the quantisation std of PoseX/PoseY
      (1 cm) and of PoseHeading (0.0001 rad).

    Process noise comes from the tube's disturbance model, the box W (default: Table 1,
    :data:`controller.law.disturbance.TABLE1_HALFWIDTH`; pass the tube's own box when it is computed
    from parameter ranges), |w_i| <= ``process_noise_bound[i]`` per step of
    ``process_noise_step_s`` (units [m, m/s, rad, rad/s]). A bound becomes a covariance by taking
    w uniform on the box (variance w_i^2 / 3, the largest-entropy distribution with that support)
    and treating it as the increment of a random walk over one step, so the covariance over a
    prediction step dt is diag(w_i^2 / 3) * dt / process_noise_step_s: exactly the tube's W at
    dt = 20 ms, added once per step as the tube adds W. (Continuous white noise of the same
    intensity, Van Loan's discretisation, would be another model: within a step the
    heading-error noise would drive de_y through A[1, 2] = (2 Cf + 2 Cr)/m, about 24 times the
    tube's de_y variance over 20 ms at 16.7 m/s.) The price of the discrete model: P depends
    slightly on how time is cut into steps, as F Q(a) F' + Q(b) is not Q(a + b) where F contracts
    (the de_y mode decays at about 15 1/s).

    Offset-free option (``disturbance_state``): d [m/s^2] enters the de_y row only, as a
    lateral acceleration. Both causes the issue names act there and nowhere else: a road bank adds
    g sin(phi) at the centre of gravity (no yaw moment), and a wrong mass scales the lateral
    acceleration the tyre forces give by m_nominal / m_true, in the de_y row only (the yaw row has
    Iz); that one is proportional to the tyre force, so constant only in steady cornering. One
    disturbance for e_y, the one controlled output, is what offset-free tracking of e_y needs.
    d is a random walk with intensity ``disturbance_random_walk_mps2_per_sqrt_s`` (its std grows
    by that much over one second) and starts at 0 with ``disturbance_initial_std_mps2`` (a bank
    of tan(phi) = 0.1 gives 0.98 m/s^2). With 0.3 and the Table 1 process noise, a simulated
    car on that bank has d_hat within 10 % of it 0.3 s after the start, scattering by about
    0.1 m/s^2 afterwards; a smaller intensity is smoother and slower to follow a change.
    ``accelerometer_sees_disturbance`` says how d shows in the lateral acceleration measurement:
    False (default) when d is a gravity component, which an accelerometer (measuring specific
    force, as the DBC's LatAccel does) does not feel; True when d is a tyre-force error (wrong
    mass, wrong stiffness), which it does feel.

    Split option (``bank_state``, needs ``disturbance_state``): the two causes as two states, both
    entering the de_y row: d (row 4) the tyre-force mismatch, which the accelerometer feels (so
    ``accelerometer_sees_disturbance`` is implied), and b (row 5) the gravity on a bank, which it
    does not. With the lateral acceleration fused, d is seen directly (the accelerometer against
    the linear tyre model) and can follow the tyres near their limit, where the mismatch changes
    as fast as the lateral acceleration does: ``disturbance_random_walk_mps2_per_sqrt_s`` is then
    that of the tyres; b, seen only through the drift it causes, is a slower random walk of
    intensity ``bank_random_walk_mps2_per_sqrt_s`` starting at 0 with
    ``bank_initial_std_mps2``.

    Road yaw acceleration (``road_yaw_acceleration``): de_psi is the car's yaw rate less the
    road's, Vx kappa. The car's yaw rate is continuous, so where the inputs' Vx kappa changes
    from one prediction step to the next, de_psi takes the change with the opposite sign at the
    step's start. False keeps the paper's model (Rajamani eq. 2.45, constant curvature), in
    which the car's yaw rate follows the road's without the yaw moment that takes.

    Gate: a measurement of m rows is fused only if its normalised innovation squared is at most
    the ``gate_probability`` quantile of chi-square with m degrees of freedom (0.999: one good
    measurement in a thousand is refused). ``soft_gate_after`` (the yaw rate only: the pose
    may jump for good, and a stuck accelerometer has no plausibility check that would end its
    run): after that many beyond the gate in a row, the next ones beyond it, up to 100 times
    the threshold (10 sigmas), are fused on the gate's edge: their innovation covariance S
    scaled by NIS / threshold, so that each moves the estimate by P threshold / innovation, a
    step that shrinks as the innovation grows, and the covariance shrinks less than for a
    measurement within. A run of innovations that large is the model's error, not an
    outlier: near the tyres' limit the linear yaw model misses the yaw acceleration, and a hard
    gate would lock the gyro out until the model agrees again (a second and more at the
    friction limit, the disturbance estimate frozen meanwhile). A spike of up to
    ``soft_gate_after`` samples is still refused, and so is anything beyond 10 sigmas (the yaw
    rate against a kinked path's curvature, a gyro gone wrong). The run's steps add up: a gyro
    stuck a few sigmas off is followed, as any other model error would be, until the node's
    yaw-rate plausibility check (the gyro's integral against the pose's heading) ends it. 0
    keeps the hard gate.

    Initialisation from the first pose with both rows: e_y and e_psi from it (with the
    measurement variances), de_y = de_psi = 0 with ``initial_lateral_speed_std_mps`` and
    ``initial_heading_rate_std_radps``. ``reinitialise_after_gated_poses`` full poses gated in a
    row mean that the filter, not the pose, is wrong (it diverged, or the localisation jumped for
    good): the filter restarts from that pose instead of locking the truth out for ever. 10 poses
    are 200 ms; 0 never restarts.

    Time and model bookkeeping:

    * ``pose_latency_s``: the localisation's latency, the belief of how long before its arrival
      a pose was taken (the pose frames carry no time of their own). 0: as it arrives, the
      filter alone. Above 0 the node fuses every measurement in the order it was taken
      (:class:`controller.law.late_pose.LatePoseEstimator`) and places the car on the path
      ahead of the pose by the distance covered in the latency, for the road's curvature (the
      paper profile's preview still starts from the pose). At most 0.5 s; the tubesteer
      profile learns it from there (:mod:`controller.node.pose_latency`).
    * ``max_measurement_lag_s``: a measurement older than the filter time by at most this much is
      fused at its own time (see :class:`ErrorStateEstimator`); an older one is refused as too
      old. 50 ms is two and a half pose cycles.
    * ``max_prediction_gap_s``: a prediction over a longer interval (the node stalled, the clock
      jumped) drops the estimate; the filter re-initialises from the next pose.
    * ``min_model_speed_mps``: the error model has 1/Vx terms; below this speed it is evaluated
      at this speed (the linear tyre model means little there anyway). ``max_speed_mps``: a
      speed above it is refused as invalid (the range of the DBC's VehicleSpeed).
    * ``discretisation``: "zoh" or the paper's "euler", as :func:`controller.law.model.discretise`
      takes them.
    * ``speed_quantum_mps``, ``dt_quantum_s``, ``model_cache_entries``: the model is evaluated at
      the speed rounded to its quantum (0.05 m/s changes the 1/Vx terms by 0.3 % at 16.7 m/s)
      and F, B are composed from cached steps of 2^k clock quanta (about 15 entries and one
      matrix exponential per speed); the composed steps are cached too. Both caches are LRU with
      ``model_cache_entries`` entries each. The filter clock advances by whole
      ``dt_quantum_s``, so rounding never accumulates into a time error.
    """

    pose_lateral_error_std_m: float = 0.03
    pose_heading_error_std_rad: float = 0.003
    yaw_rate_std_radps: float = 0.003
    lateral_acceleration_std_mps2: float = 0.1
    pose_lateral_error_min_std_m: float = 0.01 / math.sqrt(12.0)
    pose_heading_error_min_std_rad: float = 0.0001 / math.sqrt(12.0)
    process_noise_bound: tuple[float, float, float, float] = TABLE1_HALFWIDTH
    process_noise_step_s: float = 0.02
    gate_probability: float = 0.999
    soft_gate_after: int = 0
    disturbance_state: bool = False
    disturbance_random_walk_mps2_per_sqrt_s: float = 0.3
    disturbance_initial_std_mps2: float = 1.0
    accelerometer_sees_disturbance: bool = False
    bank_state: bool = False
    bank_random_walk_mps2_per_sqrt_s: float = 0.3
    bank_initial_std_mps2: float = 1.0
    road_yaw_acceleration: bool = False
    initial_lateral_speed_std_mps: float = 0.5
    initial_heading_rate_std_radps: float = 0.1
    pose_latency_s: float = 0.0
    max_measurement_lag_s: float = 0.05
    max_prediction_gap_s: float = 1.0
    min_model_speed_mps: float = 1.0
    max_speed_mps: float = 100.0
    discretisation: str = "zoh"
    speed_quantum_mps: float = 0.05
    dt_quantum_s: float = 1e-4
    model_cache_entries: int = 256
    reinitialise_after_gated_poses: int = 10

    def __post_init__(self) -> None:
        flags = {"disturbance_state", "accelerometer_sees_disturbance", "bank_state",
                 "road_yaw_acceleration"}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in flags:
                if not isinstance(value, bool):
                    raise ValueError(f"EstimatorParams.{f.name} must be a bool, got {value!r}")
            elif f.name == "discretisation":
                if value not in ("zoh", "euler"):
                    raise ValueError(f"EstimatorParams.discretisation must be 'zoh' or 'euler', "
                                     f"got {value!r}")
            elif f.name == "process_noise_bound":
                if (not isinstance(value, tuple) or len(value) != ERROR_STATE_DIM
                        or not all(_is_positive(v) and math.isfinite(v * v) for v in value)):
                    raise ValueError(f"EstimatorParams.process_noise_bound must be a tuple of "
                                     f"{ERROR_STATE_DIM} finite positive numbers, got {value!r}")
            elif f.name in ("model_cache_entries", "reinitialise_after_gated_poses",
                            "soft_gate_after"):
                least = 1 if f.name == "model_cache_entries" else 0
                if isinstance(value, bool) or not isinstance(value, int) or value < least:
                    raise ValueError(f"EstimatorParams.{f.name} must be an int >= {least}, "
                                     f"got {value!r}")
            elif f.name == "gate_probability":
                if not is_real(value) or not 0.0 < value < 1.0:
                    raise ValueError(f"EstimatorParams.gate_probability must be in (0, 1), "
                                     f"got {value!r}")
            elif f.name == "pose_latency_s":
                if not is_real(value) or not 0.0 <= value <= MAX_POSE_LATENCY_S:
                    raise ValueError(f"EstimatorParams.pose_latency_s must be in [0, "
                                     f"{MAX_POSE_LATENCY_S}] s, got {value!r}")
            elif not _is_positive(value) or not math.isfinite(value * value):
                raise ValueError(f"EstimatorParams.{f.name} must be a finite positive number "
                                 f"(with a finite square), got {value!r}")

        if self.bank_state and not self.disturbance_state:
            raise ValueError("EstimatorParams.bank_state needs disturbance_state = true")

    @property
    def disturbance_dim(self) -> int:
        """How many disturbance rows follow the error state: 0, 1 (d) or 2 (d, b)."""
        return (1 if self.disturbance_state else 0) + (1 if self.bank_state else 0)

    @property
    def state_dim(self) -> int:
        """4, 5 with the disturbance state, 6 with the bank's too."""
        return ERROR_STATE_DIM + self.disturbance_dim

    @property
    def accelerometer_feels_disturbance(self) -> bool:
        """Whether d (row 4) shows in the lateral acceleration measurement."""
        return self.disturbance_state and (self.bank_state
                                           or self.accelerometer_sees_disturbance)


def is_real(value: object) -> bool:
    if type(value) is float or type(value) is int:  # the common case, without the ABC check
        return True
    return isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)


def _is_positive(value: object) -> bool:
    return is_real(value) and math.isfinite(value) and value > 0.0


def all_finite(*values: float) -> bool:
    """Every value a finite real number (not a bool)."""
    # A loop with the float test inline, not all() over is_real: every measurement frame is
    # checked (the pose on the latency path), and a generator and a call per value cost more
    # than the tests.
    for v in values:  # noqa: SIM110 (a loop: see above)
        if not ((type(v) is float or is_real(v)) and math.isfinite(v)):
            return False
    return True


def pose_arguments_ok(t_s: float, e_y_m: float | None, e_psi_rad: float | None,
                       e_y_std_m: float | None, e_psi_std_rad: float | None) -> bool:
    """The arguments of :meth:`ErrorStateEstimator.update_pose` well-formed: ``t_s`` and every
    value given a finite real number (not a bool), at least one of the errors given, and each
    standard deviation given >= 0 with a finite square."""
    if t_s is None or (e_y_m is None and e_psi_rad is None):
        return False
    for v in (t_s, e_y_m, e_psi_rad, e_y_std_m, e_psi_std_rad):  # a loop, as in all_finite
        if v is not None and not ((type(v) is float or is_real(v)) and math.isfinite(v)):
            return False
    for v in (e_y_std_m, e_psi_std_rad):
        # v * v, not v**2: a float power overflows with an exception, a product to inf.
        if v is not None and not (v >= 0.0 and math.isfinite(v * v)):
            return False
    return True


def finite_sum(x: np.ndarray, P: np.ndarray) -> bool:
    """All entries finite: NaN and inf survive a sum, and one reduction is cheaper than isfinite."""
    # np.add.reduce(a, None) is the reduction ndarray.sum() runs, without its Python wrapper.
    return math.isfinite(np.add.reduce(x, None) + np.add.reduce(P, None))
