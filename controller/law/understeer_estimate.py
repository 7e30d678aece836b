"""The car's understeer gradient, estimated online, and the steering gain it gives the model.

The gain of the steering loop at speed is set by the understeer gradient K [rad/(m/s^2)]: in
steady cornering the road-wheel angle is delta = L r / Vx + K a (Rajamani eq. 3.15), so the
yaw rate a given angle buys is Vx / (L + K Vx^2). The model's K comes from its ``[vehicle]``
belief; a car with another balance of front and rear tyres answers the same angle with another
yaw rate: a neutral car (K = 0) turns 1.9 times as much as Table 1's car (K = 0.0046) at
80 km/h, 2.4 times at 100 km/h, and a loop tuned for the one oscillates on the other.

K is read from the car. With linear tyres of axle stiffnesses Cf, Cr, for any motion (not only
steady cornering), the two axles' slip angles differ by delta - L r / Vx, and that difference
is the axles' forces over their stiffnesses; with the forces from the lateral acceleration a and
the yaw acceleration r' (m a = Ff + Fr, Iz r' = lf Ff - lr Fr):

    delta - L r / Vx = K a + J r' + b,    J = (Iz / L) (1 / Cf + 1 / Cr),

b the wheel angle sensor's offset. The three are fitted by recursive least squares in
information form with exponential forgetting towards the prior (the model's K and J, b = 0),
on the signals through one second-order low-pass filter (a state-variable filter: it gives r'
without differencing the gyro's noise, and the relation holds for the filtered signals as it
does for the raw ones). Near their limit the tyres give less force than their linear slope
promises: the regressor is the linear tyres' acceleration that the brush tyre at the tyre
forecast's friction turns into a (:func:`controller.law.tyre_saturation.linear_equivalent_mps2`),
and a reading beyond ``max_friction_use`` is not taken.

The gain: the model's wheel angle is taken as the car's divided by
c(Vx) = (L + K_car Vx^2) / (L + K_model Vx^2): the car then answers the model's angle, in
steady state, as the model does (an effective steering ratio, as openpilot's paramsd learns
one). The law runs two fits: a steady one for the gain, and a quicker one (a higher filter
corner, ``model_filter_bandwidth_hz``; each axle's friction use judged with the yaw
acceleration's share, and a period of the corner held back after a saturated reading) whose K
and J its model's car follows (:mod:`controller.law.model_cars`) and that gives the gain once
that car's tyres have moved. Frames: a [m/s^2] is the accelerometer's (the tyres' force over
the mass, left positive), r [rad/s] the gyro's, delta [rad] the road wheel's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from controller.law.field_checks import check_flags, check_positive
from controller.law.model import VehicleParams
from controller.law.tyre_saturation import linear_equivalent_mps2

# the filter's damping ratio (Butterworth)
_DAMPING = 1.0 / math.sqrt(2.0)
# the filter's longest integration step, as w h [rad]
_MAX_FILTER_STEP = 0.1
# the smallest step of the model's car [rad/(m/s^2)] (besides 0: none)
_MIN_MODEL_STEP = 1e-4
# the smallest ratio of the model's inertia steps (besides 1: none)
_MIN_INERTIA_STEP_RATIO = 1.05
# the config's ratios (>= 1, checked on their own)
_RATIOS = ("model_inertia_step_ratio", "model_inertia_beyond_ratio", "model_inertia_max_ratio")
#: the largest share of the friction a reading of the linear-range fit of b may use
LINEAR_FRICTION_USE = 0.3
# the offset b's prior standard deviation [rad]: the DBC's sensor offsets are within 1 deg
_OFFSET_PRIOR_STD_RAD = math.radians(1.0)


@dataclass(frozen=True)
class UndersteerConfig:
    """The understeer estimate of the tubesteer law (see the module docstring).

    ``enabled`` False keeps the model's K (gain 1). ``filter_bandwidth_hz`` [Hz]: the
    state-variable filter's corner. ``time_constant_s`` [s]: the fit forgets towards the prior
    with this time constant. ``reading_std_rad`` [rad]: the standard deviation each reading of
    the filtered slip difference counts with (readings 10 ms apart are far from independent:
    more than the sensors' noise). ``gradient_prior_std_rad_per_mps2``: how far the car's K may
    lie from the model's before the readings say so (one standard deviation; the yaw term's
    prior is the model's J with a relative standard deviation of 1). Readings are taken above
    ``min_speed_mps`` [m/s] and up to ``max_friction_use`` of the friction. The gain is kept
    within [``gain_min``, ``gain_max``].

    The law's model car (:mod:`controller.law.model_cars`) follows a second, quicker fit, of
    filter corner ``model_filter_bandwidth_hz`` [Hz], in steps of ``model_step_rad_per_mps2``
    (0, or at least 0.0001: 0 keeps the configured tyres and leaves it all to the gain), only
    where that fit lies more than ``model_beyond_rad_per_mps2`` below the configured car's K;
    the gain takes up what lies between the step and the fit. Its yaw inertia follows the same
    fit's J in a geometric series of ratio ``model_inertia_step_ratio`` (1 keeps the configured
    inertia; else at least 1.05), once J lies beyond ``model_inertia_beyond_ratio`` times the J
    the fitted K explains (:mod:`controller.law.model_cars` says how), up to
    ``model_inertia_max_ratio`` times the configured inertia. ``corrects_offset``: the law
    takes the car's road-wheel angle as the measured one less the steady fit's offset b (the
    EPS's angle beside the wheel's straight ahead), in its model and in the commands.
    """

    enabled: bool = True
    filter_bandwidth_hz: float = 0.5
    time_constant_s: float = 30.0
    reading_std_rad: float = 0.01
    gradient_prior_std_rad_per_mps2: float = 0.003
    min_speed_mps: float = 5.0
    max_friction_use: float = 0.6
    gain_min: float = 0.25
    gain_max: float = 4.0
    model_step_rad_per_mps2: float = 0.0005
    model_beyond_rad_per_mps2: float = 0.002
    model_filter_bandwidth_hz: float = 2.0
    model_inertia_step_ratio: float = 1.2
    model_inertia_beyond_ratio: float = 1.25
    model_inertia_max_ratio: float = 3.0
    corrects_offset: bool = True

    @property
    def model_moves(self) -> bool:
        """Whether the law's model car follows the quick fit at all."""
        return self.model_step_rad_per_mps2 > 0.0 or self.model_inertia_step_ratio > 1.0

    def __post_init__(self) -> None:
        check_flags(self, ["enabled", "corrects_offset"])
        check_positive(self, [f.name for f in fields(self)[1:-1] if f.name not in _RATIOS],
                       may_be_zero=["model_step_rad_per_mps2", "model_beyond_rad_per_mps2"])
        if not self.max_friction_use < 1.0:
            raise ValueError("UndersteerConfig.max_friction_use must be < 1, got "
                             f"{self.max_friction_use!r}")
        if 0.0 < self.model_step_rad_per_mps2 < _MIN_MODEL_STEP:
            # each step a car with its own designs: a tiny one would build cars every frame
            raise ValueError(f"UndersteerConfig.model_step_rad_per_mps2 must be 0 or at least "
                             f"{_MIN_MODEL_STEP}, got {self.model_step_rad_per_mps2!r}")
        step = self.model_inertia_step_ratio
        if not (step == 1.0 or _MIN_INERTIA_STEP_RATIO <= step < math.inf):
            # as the gradient's: a ratio near 1 would build a car each frame
            raise ValueError(f"UndersteerConfig.model_inertia_step_ratio must be 1 or a finite "
                             f"number of at least {_MIN_INERTIA_STEP_RATIO}, got {step!r}")
        for name in ("model_inertia_beyond_ratio", "model_inertia_max_ratio"):
            if not 1.0 <= getattr(self, name) < math.inf:
                raise ValueError(f"UndersteerConfig.{name} must be a finite number >= 1, got "
                                 f"{getattr(self, name)!r}")
        if step > 1.0 and not self.model_inertia_max_ratio >= step:
            raise ValueError("UndersteerConfig.model_inertia_max_ratio must be at least "
                             f"model_inertia_step_ratio ({step!r}): no step would fit, got "
                             f"{self.model_inertia_max_ratio!r}")
        if not self.gain_min <= 1.0 <= self.gain_max:
            raise ValueError("UndersteerConfig: gain_min <= 1 <= gain_max must hold, got "
                             f"{self.gain_min!r}, {self.gain_max!r}")


def yaw_term_s2(vehicle: VehicleParams) -> float:
    """J = (Iz / L) (1 / Cf + 1 / Cr) [s^2] of the module docstring, axle stiffnesses."""
    axle_f = 2.0 * vehicle.cornering_stiffness_front_npr
    axle_r = 2.0 * vehicle.cornering_stiffness_rear_npr
    return vehicle.yaw_inertia_kgm2 / vehicle.wheelbase_m * (1.0 / axle_f + 1.0 / axle_r)


def steering_gain(wheelbase_m: float, model_gradient: float, car_gradient: float,
                  speed_mps: float) -> float:
    """c(Vx) = (L + K_car Vx^2) / (L + K_model Vx^2): the car's wheel angle over the model's
    for the same steady yaw rate (<= 0 for a car beyond its critical speed); NaN for a model
    beyond its own (no steady state to compare with)."""
    v2 = speed_mps * speed_mps
    model = wheelbase_m + model_gradient * v2
    if not model > 0.0:
        return math.nan
    return (wheelbase_m + car_gradient * v2) / model


class UndersteerEstimate:
    """The recursive fit of K, J and b (see the module docstring), one per node."""

    def __init__(self, config: UndersteerConfig, vehicle: VehicleParams,
                 bandwidth_hz: float | None = None, saturation_hold: bool = False,
                 linear_offset: bool = False) -> None:
        self.config = config
        #: whether b is also fitted from the readings in the tyres' linear range alone
        #: (:attr:`linear_offset_rad`): the same filtered signals, a second fit
        self.linear_offset = linear_offset
        #: the state-variable filter's corner [Hz]: the config's ``filter_bandwidth_hz`` unless
        #: given (the law's second, quicker fit: ``model_filter_bandwidth_hz``)
        self.bandwidth_hz = config.filter_bandwidth_hz if bandwidth_hz is None else bandwidth_hz
        #: whether a reading's friction use is judged per axle, and a period of the filter's
        #: corner held back after one beyond ``max_friction_use`` (the quick fit's gate: its
        #: short filter gives a saturated moment more weight); else on a alone, that reading only
        self.saturation_hold = saturation_hold
        if not (math.isfinite(self.bandwidth_hz) and self.bandwidth_hz > 0.0):
            raise ValueError(f"bandwidth_hz must be a finite number > 0, got {bandwidth_hz!r}")
        self.wheelbase_m = vehicle.wheelbase_m
        self.model_gradient = vehicle.understeer_gradient_rad_per_mps2
        # the yaw acceleration's share of each axle's lateral force, as an acceleration per
        # rad/s^2 [m]: Ff = m (a + r' Iz / (m lr)) lr / L, Fr = m (a - r' Iz / (m lf)) lf / L
        m, iz = vehicle.mass_kg, vehicle.yaw_inertia_kgm2
        self._yaw_share_m = (iz / (m * vehicle.cg_to_rear_m), iz / (m * vehicle.cg_to_front_m))
        j0 = yaw_term_s2(vehicle)
        self._prior = np.array([self.model_gradient, j0, 0.0])
        self._prior_info = np.diag([1.0 / config.gradient_prior_std_rad_per_mps2 ** 2,
                                    1.0 / j0 ** 2, 1.0 / _OFFSET_PRIOR_STD_RAD ** 2])
        self._prior_vector = self._prior_info @ self._prior
        self.reset()

    def reset(self) -> None:
        """Back to the prior (a car whose tyres or load have changed is a new car)."""
        self._info = self._prior_info.copy()
        self._vector = self._prior_vector.copy()
        self._theta = self._prior.copy()
        # the fit of the linear range's readings alone (``linear_offset``)
        self._linear_info = self._prior_info.copy()
        self._linear_vector = self._prior_vector.copy()
        self._linear_theta = self._prior.copy()
        # the readings since the last solve (solved when asked: the law asks once a cycle,
        # the readings come twice as often)
        self._solved = True
        # the filter's state per signal: slip difference y, linear acceleration a, yaw rate
        # r; value and derivative each
        self._filtered = np.zeros((3, 2))
        self._started = False
        self._last_s = math.nan
        # when readings are taken again after one beyond max_friction_use [s] (the filter
        # still holds it)
        self._held_until_s = -math.inf

    @property
    def gradient_rad_per_mps2(self) -> float:
        """The car's K as fitted [rad/(m/s^2)] (the model's before any reading)."""
        return float(self._fitted()[0])

    @property
    def yaw_term_s2(self) -> float:
        """The car's J as fitted [s^2] (the model's before any reading)."""
        return float(self._fitted()[1])

    @property
    def offset_rad(self) -> float:
        """The wheel angle sensor's offset b as fitted [rad] (0 before any reading)."""
        return float(self._fitted()[2])

    @property
    def linear_offset_rad(self) -> float:
        """b [rad] as fitted from the readings within ``LINEAR_FRICTION_USE`` of the friction
        alone (0 before any, and without ``linear_offset``): near their limit the tyres
        leave the brush model's curve, and the full fit's b takes up what it misses."""
        self._fitted()
        return float(self._linear_theta[2])

    def _fitted(self) -> np.ndarray:
        if not self._solved:
            self._solved = True
            theta = np.linalg.solve(self._info, self._vector)
            linear = np.linalg.solve(self._linear_info, self._linear_vector)
            if np.isfinite(theta).all() and np.isfinite(linear).all():
                self._theta, self._linear_theta = theta, linear
            else:  # readings finite but absurd (beyond the DBC's ranges): start over
                self.reset()
        return self._theta

    def gain(self, speed_mps: float, model_gradient: float | None = None) -> float:
        """c(Vx): the car's wheel angle per model angle at ``speed_mps`` [m/s] for a model
        of understeer gradient ``model_gradient`` (default: the configured car's) [rad/(m/s^2)]
        (1 when disabled, or where it has no finite value), within the config's bounds."""
        if not self.config.enabled or not math.isfinite(speed_mps):
            return 1.0
        model = self.model_gradient if model_gradient is None else model_gradient
        c = steering_gain(self.wheelbase_m, model, self.gradient_rad_per_mps2, speed_mps)
        if not math.isfinite(c):
            return 1.0
        return min(max(c, self.config.gain_min), self.config.gain_max)

    def update(self, now_s: float, speed_mps: float, yaw_rate_radps: float,
               lateral_acceleration_mps2: float, wheel_rad: float,
               friction_mps2: float) -> None:
        """Take one reading at ``now_s`` [s]: speed, gyro, accelerometer, the road-wheel angle
        then, and the friction mu g [m/s^2] the tyre forecast has. A non-finite reading or one
        below the speed is not taken (and restarts the filter)."""
        cfg = self.config
        values = (now_s, speed_mps, yaw_rate_radps, lateral_acceleration_mps2, wheel_rad,
                  friction_mps2)
        if (not cfg.enabled or not all(math.isfinite(x) for x in values)
                or speed_mps < cfg.min_speed_mps or friction_mps2 <= 0.0):
            self._started = False
            return
        a = float(lateral_acceleration_mps2)
        dt = now_s - self._last_s
        self._last_s = now_s
        linear = float(linear_equivalent_mps2(np.array(a), friction_mps2))
        signals = np.array([wheel_rad - self.wheelbase_m * yaw_rate_radps / speed_mps,
                            linear, yaw_rate_radps])
        if not self._started or not 0.0 < dt <= 0.1:
            # start the filter at rest on the reading: no transient from zero (and nothing
            # saturated in it to hold back, whatever the clock did)
            self._filtered[:, 0] = signals
            self._filtered[:, 1] = 0.0
            self._started = True
            self._held_until_s = -math.inf
            return
        w = 2.0 * math.pi * self.bandwidth_hz
        f = self._filtered
        # semi-implicit Euler of x'' = w^2 (u - x) - 2 zeta w x', in steps of w h <= 0.1 (close
        # to the continuous filter: at 2 Hz and 100 Hz, two steps a reading)
        steps = max(1, math.ceil(w * dt / _MAX_FILTER_STEP))
        h = dt / steps
        for _ in range(steps):
            f[:, 1] += h * (w * w * (signals - f[:, 0]) - 2.0 * _DAMPING * w * f[:, 1])
            f[:, 0] += h * f[:, 1]
        keep = math.exp(-dt / cfg.time_constant_s)
        self._info = keep * self._info + (1.0 - keep) * self._prior_info
        self._vector = keep * self._vector + (1.0 - keep) * self._prior_vector
        if self.linear_offset:
            self._linear_info = keep * self._linear_info + (1.0 - keep) * self._prior_info
            self._linear_vector = keep * self._linear_vector + (1.0 - keep) * self._prior_vector
        if self.saturation_hold:
            # each axle's share of the friction, the yaw acceleration's load included (in a
            # quick change of direction near the limit one axle saturates while a alone looks
            # moderate), and then a period of the filter's corner held back (its signals still
            # carry the saturated reading)
            front, rear = self._yaw_share_m
            use = max(abs(a + front * f[2, 1]), abs(a - rear * f[2, 1])) / friction_mps2
            if use > cfg.max_friction_use:
                self._held_until_s = now_s + 1.0 / self.bandwidth_hz
            take = now_s >= self._held_until_s
        else:
            take = abs(a) / friction_mps2 <= cfg.max_friction_use
        phi = np.array([f[1, 0], f[2, 1], 1.0])
        weight = 1.0 / cfg.reading_std_rad ** 2
        if take:
            self._info += weight * np.outer(phi, phi)
            self._vector += weight * phi * f[0, 0]
        if self.linear_offset and abs(a) / friction_mps2 <= min(cfg.max_friction_use,
                                                                LINEAR_FRICTION_USE):
            self._linear_info += weight * np.outer(phi, phi)
            self._linear_vector += weight * phi * f[0, 0]
        self._solved = False
