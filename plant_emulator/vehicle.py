"""The car: a nonlinear dynamic single-track model on a banked plane, integrated with RK4.

Frames:

* World (road-plane) frame: X, Y in the plane of the road, Z normal to it. On a flat road X is
  east and Y north; on a banked road the plane is tilted about the X axis (see :class:`RoadParams`),
  and X, Y are the localisation's metric coordinates in that plane.
* Body frame: x forward, y left, z up (ISO 8855), origin at the centre of gravity.

State (:class:`VehicleState`): position X, Y [m], yaw psi [rad] (unwrapped, counter-clockwise from
X), body velocities vx, vy [m/s], yaw rate r [rad/s], and the integral of the speed error of the
speed-hold loop [m]. Equations (Rajamani, *Vehicle Dynamics and Control*, 2nd ed., ch. 2 and 4):

    m (dvx/dt - vy r) = Fx_r - Fy_f sin(delta)             + m g_x
    m (dvy/dt + vx r) = Fy_f cos(delta) + Fy_r            + m g_y
    Iz dr/dt          = lf Fy_f cos(delta) - lr Fy_r
    dX/dt = vx cos(psi) - vy sin(psi),  dY/dt = vx sin(psi) + vy cos(psi),  dpsi/dt = r

with g_x, g_y the components along the body axes of the gravity that lies in the road plane.

Tyres: Fiala brush model per axle (:mod:`plant_emulator.tyre`) with the axle cornering stiffness
2 Cf, 2 Cr (Cf, Cr per tyre, the convention of the controller and of paper eq. 6), saturating at
mu Fz of the axle. Axle loads from the geometry: the normal load m g cos(phi) split by lf, lr, with
the longitudinal load transfer h Fx / L of the drive force Fx (rear-wheel drive). The rear axle's
lateral force limit is reduced for the drive force it carries (friction circle):
sqrt((mu Fz_r)^2 - Fx^2).

Speed: a PI loop on the rear axle's drive force holds the longitudinal speed at a set point, as a
cruise control would; no aerodynamic drag or rolling resistance (the loop would cancel them).

Integration: classic RK4 at a fixed step (1 ms by default). The stiffest terms are the damping
of sideslip and yaw, (2Cf + 2Cr) / (m vx) and (2Cf lf^2 + 2Cr lr^2) / (Iz vx): 240 and 430 1/s
at 1 m/s for the Table 1 car, 14 and 26 1/s at 16.7 m/s. A 1 ms step keeps |lambda h| below 0.5,
far inside RK4's stability region (2.8 on the real axis), at every speed the model is valid at,
and makes the integration error negligible beside the model's; the actuator updates at the same
rate and the road-wheel angle is held over each step.

Model limits: the slip angles use max(vx, 1 m/s), so the model is only meaningful above about
1 m/s; no roll, no lateral load transfer, no tyre relaxation length.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from plant_emulator.tyre import fiala_lateral_force_n

G_MPS2 = 9.81
# Below this speed the slip-angle kinematics are singular; the model is not meant to run there.
MIN_SLIP_SPEED_MPS = 1.0
# The speed loop may use at most this fraction of the rear axle's friction for drive or braking,
# as a traction control would, so that a speed correction never takes away the rear's grip.
DRIVE_FORCE_FRICTION_FRACTION = 0.5
#: below this speed [m/s] the driver's brake force fades out (it stops the car, never reverses it)
BRAKE_FADE_SPEED_MPS = 0.5


def _require_finite_positive(obj: object, allow_zero: tuple[str, ...] = ()) -> None:
    for f in fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, f.name)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{type(obj).__name__}.{f.name} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"{type(obj).__name__}.{f.name} must be finite, got {value!r}")
        if value < 0.0 or (value == 0.0 and f.name not in allow_zero):
            bound = ">= 0" if f.name in allow_zero else "> 0"
            raise ValueError(f"{type(obj).__name__}.{f.name} must be {bound}, got {value!r}")


@dataclass(frozen=True)
class VehicleParams:
    """The true car. Defaults: the nominal car of the paper's Table 1.

    ``cornering_stiffness_front_npr`` and ``cornering_stiffness_rear_npr`` [N/rad] are per TYRE;
    an axle has twice the value. ``cg_height_m`` is not in Table 1: 0.55 m is typical of a
    mid-size saloon (CommonRoad's BMW 320i parameter set has 0.57 m).
    """

    mass_kg: float = 1412.0
    yaw_inertia_kgm2: float = 1523.0
    cg_to_front_m: float = 1.016
    cg_to_rear_m: float = 1.562
    cg_height_m: float = 0.55
    cornering_stiffness_front_npr: float = 60000.0
    cornering_stiffness_rear_npr: float = 110000.0

    def __post_init__(self) -> None:
        _require_finite_positive(self, allow_zero=("cg_height_m",))

    @property
    def wheelbase_m(self) -> float:
        return self.cg_to_front_m + self.cg_to_rear_m

    @property
    def front_axle_stiffness_npr(self) -> float:
        """Cornering stiffness of the front axle (both tyres) [N/rad]."""
        return 2.0 * self.cornering_stiffness_front_npr

    @property
    def rear_axle_stiffness_npr(self) -> float:
        """Cornering stiffness of the rear axle (both tyres) [N/rad]."""
        return 2.0 * self.cornering_stiffness_rear_npr


@dataclass(frozen=True)
class RoadParams:
    """Road surface and geometry.

    ``friction`` is the tyre-road friction coefficient mu [-]. ``bank_angle_rad`` is the angle phi
    of the road plane about the world X axis: positive raises the +Y (left, for a car driving
    along +X) side, so gravity pulls the car towards -Y with g sin(phi) in the plane, and the
    normal load is m g cos(phi). The paper's bank is tan(phi) = 0.1 (phi = 5.71 deg).
    """

    friction: float = 1.0
    bank_angle_rad: float = 0.0

    def __post_init__(self) -> None:
        for name in ("friction", "bank_angle_rad"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) \
                    or not math.isfinite(value):
                raise ValueError(f"RoadParams.{name} must be a finite number, got {value!r}")
        if self.friction <= 0.0:
            raise ValueError(f"RoadParams.friction must be > 0, got {self.friction!r}")
        if abs(self.bank_angle_rad) >= math.pi / 4:
            raise ValueError(f"RoadParams.bank_angle_rad must be within +/-pi/4, "
                             f"got {self.bank_angle_rad!r}")


@dataclass(frozen=True)
class SpeedHoldParams:
    """The longitudinal PI loop: drive force = m (kp e + ki integral(e)), e = set point - vx.

    ``bandwidth_radps`` is the natural frequency of the critically damped speed loop
    (kp = 2 w, ki = w^2 for dvx/dt = Fx / m). ``brake_decel_mps2`` > 0 is the driver's foot on
    the brake: the force is then -m times it, through the one longitudinal force of the model
    (the drive axle's), capped as the drive force is (half the rear axle's grip: about 1.9
    m/s^2 on a dry road, 0.8 on mu 0.4) and fading out below ``BRAKE_FADE_SPEED_MPS``, so that
    it stops the car and no more; the loop's integral is held, so that the loop takes over
    again where it left off when the pedal is released.
    """

    setpoint_mps: float
    bandwidth_radps: float = 1.0
    brake_decel_mps2: float = 0.0

    def __post_init__(self) -> None:
        _require_finite_positive(self, allow_zero=("brake_decel_mps2",))


@dataclass(frozen=True, slots=True)
class VehicleState:
    """True state; see the module docstring for frames and units."""

    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    vy_mps: float
    yaw_rate_radps: float
    speed_error_integral_m: float = 0.0


@dataclass(frozen=True, slots=True)
class VehicleOutputs:
    """Forces and accelerations at one state and steering angle.

    ``lat_accel_mps2`` is the kinematic lateral acceleration of the centre of gravity along the
    body y axis, dvy/dt + vx r (the paper's a_y). ``lat_specific_force_mps2`` is what a body-fixed
    accelerometer reads: the tyre forces over the mass, i.e. a_y minus the gravity component along
    body y; on a flat road the two are equal, on a bank they differ by g sin(phi) cos(psi).
    Slip angles [rad] and lateral forces [N] are per axle, positive to the left; the force limits
    [N] are mu Fz of each axle after the drive force's share.
    """

    drive_force_n: float
    normal_load_front_n: float
    normal_load_rear_n: float
    slip_front_rad: float
    slip_rear_rad: float
    lateral_force_front_n: float
    lateral_force_rear_n: float
    force_limit_front_n: float
    force_limit_rear_n: float
    lat_accel_mps2: float
    lat_specific_force_mps2: float
    long_accel_mps2: float


_Vec = tuple[float, float, float, float, float, float, float]


class VehicleDynamics:
    """The equations of motion of one car on one road under one speed hold (the module
    docstring), with what they need of the parameters worked out once: the plant evaluates
    them four times a step, a thousand steps a second. Every expression is the one of the
    equations, in the same order of operations, so the numbers do not depend on it."""

    __slots__ = (
        "_L",
        "_brake_n",
        "_cf",
        "_cr",
        "_fx_cap",
        "_g_sin_phi",
        "_h",
        "_iz",
        "_lf",
        "_lr",
        "_m",
        "_mu",
        "_setpoint",
        "_two_w",
        "_w2",
        "_weight_lf",
        "_weight_lr",
        "car",
        "road",
        "speed",
    )

    def __init__(self, car: VehicleParams, road: RoadParams, speed: SpeedHoldParams) -> None:
        self.car, self.road, self.speed = car, road, speed
        m, lf, lr, L = car.mass_kg, car.cg_to_front_m, car.cg_to_rear_m, car.wheelbase_m
        mu = road.friction
        sin_phi, cos_phi = math.sin(road.bank_angle_rad), math.cos(road.bank_angle_rad)
        weight_n = m * G_MPS2 * cos_phi
        self._m, self._iz, self._lf, self._lr, self._L = m, car.yaw_inertia_kgm2, lf, lr, L
        self._h, self._mu = car.cg_height_m, mu
        self._cf, self._cr = car.front_axle_stiffness_npr, car.rear_axle_stiffness_npr
        self._weight_lr, self._weight_lf = weight_n * lr, weight_n * lf
        self._fx_cap = DRIVE_FORCE_FRICTION_FRACTION * mu * weight_n * lf / L
        # the brake's force before the fade (used only with the foot on the pedal)
        self._brake_n = max(-m * speed.brake_decel_mps2, -self._fx_cap)
        self._g_sin_phi = -G_MPS2 * sin_phi
        w = speed.bandwidth_radps
        self._two_w, self._w2, self._setpoint = 2.0 * w, w * w, speed.setpoint_mps

    def derivative(self, state: VehicleState, steer_rad: float) -> VehicleState:
        """d(state)/dt at road-wheel angle ``steer_rad`` [rad], as a VehicleState of rates."""
        return VehicleState(*self._evaluate(_as_tuple(state), steer_rad, False)[0])

    def outputs(self, state: VehicleState, steer_rad: float) -> VehicleOutputs:
        """Tyre forces, loads and accelerations at ``state`` with road-wheel angle
        ``steer_rad``."""
        return VehicleOutputs(*self._evaluate(_as_tuple(state), steer_rad, True)[1])

    def step_rk4(self, state: VehicleState, steer_rad: float, dt_s: float) -> VehicleState:
        """Advance ``state`` by ``dt_s`` [s] with the road-wheel angle held at ``steer_rad``."""
        x, y, psi, vx, vy, r, e = _as_tuple(state)
        evaluate = self._evaluate
        k1 = evaluate((x, y, psi, vx, vy, r, e), steer_rad, False)[0]
        h2 = 0.5 * dt_s
        k2 = evaluate((x + h2 * k1[0], y + h2 * k1[1], psi + h2 * k1[2], vx + h2 * k1[3],
                       vy + h2 * k1[4], r + h2 * k1[5], e + h2 * k1[6]), steer_rad, False)[0]
        k3 = evaluate((x + h2 * k2[0], y + h2 * k2[1], psi + h2 * k2[2], vx + h2 * k2[3],
                       vy + h2 * k2[4], r + h2 * k2[5], e + h2 * k2[6]), steer_rad, False)[0]
        k4 = evaluate((x + dt_s * k3[0], y + dt_s * k3[1], psi + dt_s * k3[2],
                       vx + dt_s * k3[3], vy + dt_s * k3[4], r + dt_s * k3[5],
                       e + dt_s * k3[6]), steer_rad, False)[0]
        h6 = dt_s / 6.0
        return VehicleState(*(a + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
                              for a, b1, b2, b3, b4 in zip((x, y, psi, vx, vy, r, e), k1, k2,
                                                           k3, k4, strict=True)))

    def _evaluate(self, s: _Vec, steer_rad: float, with_outputs: bool
                  ) -> tuple[_Vec, tuple[float, ...]]:
        """Derivative of the state tuple, and (``with_outputs``) the intermediate quantities
        of VehicleOutputs."""
        _, _, psi, vx, vy, r, e_int = s
        m, lf, lr, L, h, mu = self._m, self._lf, self._lr, self._L, self._h, self._mu

        # Speed hold: critically damped PI; clamped like a traction control, with anti-windup.
        err = self._setpoint - vx
        fx_cmd = m * (self._two_w * err + self._w2 * e_int)
        fx_cap = self._fx_cap
        if self.speed.brake_decel_mps2 > 0.0:
            # fading out towards standstill: the brake stops the car and does not reverse it
            fade = min(max(vx / BRAKE_FADE_SPEED_MPS, 0.0), 1.0)
            fx, de_int = fade * self._brake_n, 0.0
        else:
            fx = min(max(fx_cmd, -fx_cap), fx_cap)
            saturated_same_way = (fx_cmd > fx_cap and err > 0.0) or (fx_cmd < -fx_cap
                                                                    and err < 0.0)
            de_int = 0.0 if saturated_same_way else err

        # Normal loads; the pitch moment of the drive force at the contact patch moves load
        # rearwards.
        fz_f = max((self._weight_lr - h * fx) / L, 0.0)
        fz_r = max((self._weight_lf + h * fx) / L, 0.0)
        limit_f = mu * fz_f
        limit_r = math.sqrt(max((mu * fz_r) ** 2 - fx * fx, 0.0))

        vx_slip = max(vx, MIN_SLIP_SPEED_MPS)
        alpha_f = steer_rad - math.atan2(vy + lf * r, vx_slip)
        alpha_r = -math.atan2(vy - lr * r, vx_slip)
        fy_f = fiala_lateral_force_n(alpha_f, self._cf, limit_f)
        fy_r = fiala_lateral_force_n(alpha_r, self._cr, limit_r)

        sin_psi, cos_psi = math.sin(psi), math.cos(psi)
        g_x = self._g_sin_phi * sin_psi
        g_y = self._g_sin_phi * cos_psi
        sin_d, cos_d = math.sin(steer_rad), math.cos(steer_rad)
        spec_x = (fx - fy_f * sin_d) / m
        spec_y = (fy_f * cos_d + fy_r) / m

        dvx = vy * r + spec_x + g_x
        dvy = -vx * r + spec_y + g_y
        dr = (lf * fy_f * cos_d - lr * fy_r) / self._iz
        deriv = (vx * cos_psi - vy * sin_psi, vx * sin_psi + vy * cos_psi, r, dvx, dvy, dr,
                 de_int)
        if not with_outputs:
            return deriv, ()
        extra = (fx, fz_f, fz_r, alpha_f, alpha_r, fy_f, fy_r, limit_f, limit_r,
                 spec_y + g_y, spec_y, spec_x + g_x + vy * r)
        return deriv, extra


def _as_tuple(state: VehicleState) -> _Vec:
    return (state.x_m, state.y_m, state.yaw_rad, state.vx_mps, state.vy_mps,
            state.yaw_rate_radps, state.speed_error_integral_m)


def derivative(state: VehicleState, steer_rad: float, car: VehicleParams, road: RoadParams,
               speed: SpeedHoldParams) -> VehicleState:
    """d(state)/dt at road-wheel angle ``steer_rad`` [rad], as a VehicleState of rates."""
    return VehicleDynamics(car, road, speed).derivative(state, steer_rad)


def outputs(state: VehicleState, steer_rad: float, car: VehicleParams, road: RoadParams,
            speed: SpeedHoldParams) -> VehicleOutputs:
    """Tyre forces, loads and accelerations at ``state`` with road-wheel angle ``steer_rad``."""
    return VehicleDynamics(car, road, speed).outputs(state, steer_rad)


def step_rk4(state: VehicleState, steer_rad: float, car: VehicleParams, road: RoadParams,
             speed: SpeedHoldParams, dt_s: float) -> VehicleState:
    """Advance ``state`` by ``dt_s`` [s] with the road-wheel angle held at ``steer_rad`` [rad]
    (a loop over many steps keeps one :class:`VehicleDynamics` instead)."""
    return VehicleDynamics(car, road, speed).step_rk4(state, steer_rad, dt_s)
