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

The gain: the model is kept (its offline design too) and its wheel angle is taken as the car's
divided by c(Vx) = (L + K_car Vx^2) / (L + K_model Vx^2): the car then answers the model's
angle, in steady state, as the model does (an effective steering ratio, as openpilot's paramsd
learns one). Frames: a [m/s^2] is the accelerometer's (the tyres' force over the mass, left
positive), r [rad/s] the gyro's, delta [rad] the road wheel's.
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
    within [``gain_min``, ``gain_max``]."""

    enabled: bool = True
    filter_bandwidth_hz: float = 0.5
    time_constant_s: float = 30.0
    reading_std_rad: float = 0.01
    gradient_prior_std_rad_per_mps2: float = 0.003
    min_speed_mps: float = 5.0
    max_friction_use: float = 0.6
    gain_min: float = 0.25
    gain_max: float = 4.0

    def __post_init__(self) -> None:
        check_flags(self, ["enabled"])
        check_positive(self, [f.name for f in fields(self)[1:]])
        if not self.max_friction_use < 1.0:
            raise ValueError("UndersteerConfig.max_friction_use must be < 1, got "
                             f"{self.max_friction_use!r}")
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

    def __init__(self, config: UndersteerConfig, vehicle: VehicleParams) -> None:
        self.config = config
        self.wheelbase_m = vehicle.wheelbase_m
        self.model_gradient = vehicle.understeer_gradient_rad_per_mps2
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
        # the readings since the last solve (solved when asked: the law asks once a cycle,
        # the readings come twice as often)
        self._solved = True
        # the filter's state per signal: slip difference y, linear acceleration a, yaw rate
        # r; value and derivative each
        self._filtered = np.zeros((3, 2))
        self._started = False
        self._last_s = math.nan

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

    def _fitted(self) -> np.ndarray:
        if not self._solved:
            self._solved = True
            theta = np.linalg.solve(self._info, self._vector)
            if np.isfinite(theta).all():
                self._theta = theta
            else:  # readings finite but absurd (beyond the DBC's ranges): start over
                self.reset()
        return self._theta

    def gain(self, speed_mps: float) -> float:
        """c(Vx): the car's wheel angle per model angle at ``speed_mps`` [m/s] (1 when
        disabled, or where it has no finite value), within the config's bounds."""
        if not self.config.enabled or not math.isfinite(speed_mps):
            return 1.0
        c = steering_gain(self.wheelbase_m, self.model_gradient, self.gradient_rad_per_mps2,
                          speed_mps)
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
        use = abs(a) / friction_mps2
        linear = float(linear_equivalent_mps2(np.array(a), friction_mps2))
        signals = np.array([wheel_rad - self.wheelbase_m * yaw_rate_radps / speed_mps,
                            linear, yaw_rate_radps])
        dt = now_s - self._last_s
        self._last_s = now_s
        if not self._started or not 0.0 < dt <= 0.1:
            # start the filter at rest on the reading: no transient from zero
            self._filtered[:, 0] = signals
            self._filtered[:, 1] = 0.0
            self._started = True
            return
        w = 2.0 * math.pi * cfg.filter_bandwidth_hz
        f = self._filtered
        # semi-implicit Euler of x'' = w^2 (u - x) - 2 zeta w x' (stable for w dt << 1: at
        # 0.5 Hz and 100 Hz, w dt = 0.03)
        f[:, 1] += dt * (w * w * (signals - f[:, 0]) - 2.0 * _DAMPING * w * f[:, 1])
        f[:, 0] += dt * f[:, 1]
        keep = math.exp(-dt / cfg.time_constant_s)
        self._info = keep * self._info + (1.0 - keep) * self._prior_info
        self._vector = keep * self._vector + (1.0 - keep) * self._prior_vector
        if use <= cfg.max_friction_use:
            phi = np.array([f[1, 0], f[2, 1], 1.0])
            weight = 1.0 / cfg.reading_std_rad ** 2
            self._info += weight * np.outer(phi, phi)
            self._vector += weight * phi * f[0, 0]
        self._solved = False
