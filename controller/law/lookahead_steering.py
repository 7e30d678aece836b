"""One cycle of the tubesteer steering law: dead-time compensation, the road ahead, the QP.

Pure: the caller (the node) passes the estimate, the measured wheel angle, the speed, where the
car is on the path and the command it last sent; :class:`LookaheadSteering` keeps the commands
sent within the dead time (the actuator still has to apply them) and the MPC's last plan.

Timing (the frame of every time here is the node's clock [s]):

* the measured wheel angle taken at ``steer_time_s`` is carried to ``now_s`` by the lag model with
  the commands in force at the actuator then (a command sent at t acts from t + dead time);
* the augmented state at ``now_s`` is predicted over the dead time with the commands already sent
  (Autoware's mpc_lateral_controller does the same): the first input the QP chooses is the first
  that can still act;
* the curvature at each stage k is the path's at the arc length the car reaches then,
  s + Vx (dead_time + k T), entering as the known yaw-rate input r_k = Vx kappa_k;
* the lateral-acceleration disturbance at each stage is the filter's, plus the change of the
  tyres' shortfall from where the car is to the road's demand there, and the yaw-acceleration
  disturbance the shortfall's yaw moment, each axle at its own friction use with the road's
  yaw acceleration Vx^2 dkappa/ds there (:func:`controller.law.tyre_saturation.axle_forecast`),
  at the friction fitted to what the car has shown;
* the model's wheel angle is the car's over the steering gain c of the car's understeer
  gradient, estimated online (:mod:`controller.law.understeer_estimate`): the wheel angles and
  commands the law is given (the EPS's) less the same fit's offset b are the car's, divided by
  c the model's; its request and plan are the model's times c plus b, and the QP's angle and
  rate bounds are the EPS's moved by b and over c, so that the command keeps them;
  for a car that understeers much less than the configured one, or turns more slowly, the
  model's car itself follows a quicker fit (:mod:`controller.law.model_cars`: its rear tyres
  softened to the K learnt, its yaw inertia raised to the yaw term J learnt, its MPC and the
  filter's model with it), so that the yaw dynamics are the car's as well as the steady gain:
  c is then the gain from the model's car to the car. The
  change is made after the cycle's command has gone out (:meth:`LookaheadSteering.observe`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from controller.law.actuator_model import ActuatorModel, CommandHistory, lag_step
from controller.law.dead_time_estimate import DeadTimeEstimate
from controller.law.lookahead_config import LookaheadConfig
from controller.law.lookahead_model import STEER, DiscreteLookahead
from controller.law.lookahead_mpc import LookaheadDesign, LookaheadMpc
from controller.law.model import G_MPS2, VehicleParams
from controller.law.model_cars import ModelCar, ModelCars
from controller.law.mpc_result import MpcResult
from controller.law.path import ReferencePath
from controller.law.steering_law import CycleInputs, SteeringDecision
from controller.law.tyre_saturation import TyreFit, axle_forecast, forecast_mps2
from controller.law.understeer_estimate import UndersteerEstimate

# the understeer gradient's change [rad/(m/s^2)] after which the tyre fit starts over: a
# tenth of Table 1's car's (the steady yaw gain at 80 km/h moves by about 5 %)
_REFIT_GRADIENT = 0.0005
# durations of the dead-time segments are cached at this resolution [s]
_SEGMENT_QUANTUM_S = 1e-4


def state_and_disturbance_covariance(filter_covariance: np.ndarray) -> np.ndarray:
    """The covariance of the MPC's (z, d) (6 x 6) from the filter's: its 4 error rows, then
    its disturbances, whose sum is the MPC's d. The wheel angle's row is zero: it is measured,
    and carried over the dead time by the commands sent."""
    P = np.asarray(filter_covariance, dtype=float)
    out = np.zeros((6, 6))
    out[:4, :4] = P[:4, :4]
    if P.shape[0] > 4:
        out[:4, 5] = out[5, :4] = P[:4, 4:].sum(axis=1)
        out[5, 5] = P[4:, 4:].sum()
    return out


@dataclass(frozen=True, slots=True)
class LookaheadCycle:
    """What one cycle decided, and the state it started from (for the record)."""

    result: MpcResult
    state_after_dead_time: np.ndarray
    wheel_angle_now_rad: float


class LookaheadSteering:
    """The tubesteer law of one node: MPC, actuator model and the commands in the dead time."""

    uses_covariance = True

    def __init__(self, vehicle: VehicleParams, actuator: ActuatorModel,
                 config: LookaheadConfig) -> None:
        self.actuator = actuator
        self.config = config
        self.cars = ModelCars(vehicle, actuator, config)
        # the speed of the last motion taken in [m/s] (a new model car's design is built there)
        self._motion_speed_mps = math.nan
        estimate = config.dead_time
        self.dead_time_estimate = (DeadTimeEstimate(estimate, actuator.dead_time_s,
                                                    actuator.time_constant_s)
                                   if estimate.enabled else None)
        # commands older than the longest dead time plus the oldest wheel measurement still
        # matter, and the estimate's window behind its longest candidate; and a command period
        # and a measurement's more: the oldest command kept is the one in force before the
        # span, and the measurements come between the commands
        span = (max(estimate.max_dead_time_s + 0.2, estimate.span_s) if estimate.enabled
                else actuator.dead_time_s + 0.2)
        self.history = CommandHistory(span + 2.0 * config.sample_time_s)
        self._segments: dict[tuple[float, int], DiscreteLookahead] = {}
        self.tyres = TyreFit(config.tyre)
        self._fit_time_s = math.nan
        self.understeer = UndersteerEstimate(config.understeer, vehicle,
                                             linear_offset=config.understeer.corrects_offset)
        # the quicker fit the model's car follows (and, once it has moved, the gain)
        self.model_understeer = UndersteerEstimate(
            config.understeer, vehicle, config.understeer.model_filter_bandwidth_hz,
            saturation_hold=True)
        self._gradient_at_fit = self.understeer.gradient_rad_per_mps2

    @property
    def mpc(self) -> LookaheadMpc:
        """The MPC of the model's car now."""
        return self.cars.mpc

    def prepare(self, speeds_mps: list[float] | None = None) -> int:
        self.cars.configured.prepare(speeds_mps)
        return self.cars.configured.design_count

    @property
    def designs(self) -> dict:
        """The configured car's offline design built so far, per grid speed (for a design
        file: the model cars the estimate moves to are built when met)."""
        return self.cars.configured.designs

    def add_designs(self, designs: dict) -> int:
        """Take a design of the configured car built before; returns how many speed points
        the law has then."""
        self.cars.configured.add_designs(designs)
        return len(self.cars.configured.designs)

    @property
    def model_vehicle(self) -> VehicleParams:
        """The car the model (the MPC's, and the filter's) is of now: the configured one, or
        the one the understeer estimate has moved it to."""
        return self.cars.vehicle_now

    def covers(self, speed_mps: float) -> bool:
        grid = self.config.grid
        return grid.min_mps - grid.step_mps / 2 <= speed_mps <= grid.max_mps + grid.step_mps / 2

    def reset(self) -> None:
        """Forget the plan and the commands (the wheel no longer follows them); what the law
        has learnt of the car (its dead time aside: the actuator is told anew) stays."""
        self.mpc.reset()
        self.history.clear()
        if self.dead_time_estimate is not None:
            self.dead_time_estimate.reset()

    @property
    def dead_time_s(self) -> float:
        """The dead time [s] the compensation uses: the online estimate, or the belief."""
        estimate = self.dead_time_estimate
        return self.actuator.dead_time_s if estimate is None else estimate.dead_time_s

    @property
    def understeer_gradient_rad_per_mps2(self) -> float:
        """The car's understeer gradient the model's wheel angle is scaled to [rad/(m/s^2)]:
        the online estimate the gain is taken from (:attr:`_gain_estimate`), or the
        configured car's with the estimate disabled."""
        u = self._gain_estimate
        return u.gradient_rad_per_mps2 if u.config.enabled else u.model_gradient

    @property
    def _gain_estimate(self) -> UndersteerEstimate:
        """The fit the gain is taken from: the steady one while the model has the configured
        car's tyres (its inertia may have moved), the quick one the model's car follows once
        its tyres have moved."""
        if self.cars.gradient == self.cars.configured_gradient:
            return self.understeer
        return self.model_understeer

    def _gain(self, speed_mps: float) -> float:
        """c: the car's wheel angle per angle of the model's car at ``speed_mps``."""
        return self._gain_estimate.gain(speed_mps, self.cars.gradient)

    def sent(self, t_s: float, command_rad: float) -> None:
        """A command the actuator follows was sent at ``t_s``."""
        self.history.add(t_s, command_rad)

    def decide(self, inputs: CycleInputs) -> SteeringDecision:
        """The cycle's request: :meth:`step` on the node's inputs (the last command stands in
        for a wheel angle not yet measured)."""
        disturbance = inputs.disturbance_mps2
        steer, steer_t = inputs.steer_rad, inputs.steer_time_s
        if not (math.isfinite(steer) and math.isfinite(steer_t)):
            steer, steer_t = inputs.last_command_rad, inputs.now_s
        result = self.step(inputs.now_s, inputs.state[:4], disturbance, steer, steer_t,
                           inputs.speed_mps, inputs.path, inputs.arc_length_m,
                           inputs.last_command_rad,
                           inputs.covariance, inputs.bank_mps2).result
        return SteeringDecision(result.delta_feedback_rad, result.delta_feedback_rad, math.nan,
                                disturbance, result, result.nominal_inputs.tolist()[1:])

    def observe(self, steer_rad: float, steer_time_s: float, following: bool) -> None:
        """Take in the wheel angle [rad] measured at ``steer_time_s`` once the cycle's command
        has gone out, and whether the actuator follows the commands: the dead-time estimate
        learns from it; then the model's car moves if the quick fit asks for another (off the
        latency path: a new car's design is built first, about 5 ms; if that raises, the car
        stays and the error propagates), or, a moved car kept, one of its designs next to the
        speed is built if missing. The caller moves its filter to :attr:`model_vehicle`
        after."""
        if self.dead_time_estimate is not None:
            self.dead_time_estimate.update(steer_time_s, steer_rad, self.history, following)
        if self.config.understeer.model_moves:
            target = self.cars.target(self.model_understeer.gradient_rad_per_mps2,
                                      self.model_understeer.yaw_term_s2)
            speed = self._motion_speed_mps
            if target is not None and math.isfinite(speed):
                self._move_car(target, speed)
            elif self.mpc is not self.cars.configured and math.isfinite(speed):
                # a moved car's designs are built as its speeds come: the next one here,
                # after the command, rather than within a cycle when the speed gets there
                self.mpc.build_neighbour(speed)

    def observe_motion(self, now_s: float, speed_mps: float, yaw_rate_radps: float,
                       lateral_acceleration_mps2: float, wheel_rad: float) -> None:
        """The car's motion at ``now_s`` (VehicleDynamics) and the wheel angle then [rad]: the
        understeer estimates learn from it, in every mode (a driver's steering tells them as
        much as the law's); the quick one's choice of the model's car is made in
        :meth:`observe`."""
        self.tyres.delivered(now_s, lateral_acceleration_mps2, yaw_rate_radps * speed_mps)
        friction = self.tyres.friction * G_MPS2
        self.understeer.update(now_s, speed_mps, yaw_rate_radps, lateral_acceleration_mps2,
                               wheel_rad, friction)
        if self.config.understeer.model_moves:
            self.model_understeer.update(now_s, speed_mps, yaw_rate_radps,
                                         lateral_acceleration_mps2, wheel_rad, friction)
            self._motion_speed_mps = speed_mps

    def _move_car(self, target: ModelCar, speed_mps: float) -> None:
        """Make the model car ``target`` the current one; the last plan goes along as the
        car's wheel angles, and the tyre fit starts over (it read the car against the old
        model: kept over a change of the inertia alone, it left one of the 40 drawn cars of
        docs/method.md 0.8 m off the path)."""
        old_gain = self._gain(speed_mps)
        plan = self.mpc.plan
        self.cars.switch(target, speed_mps)
        self._segments.clear()
        self.tyres.reset()
        self._gradient_at_fit = self.understeer_gradient_rad_per_mps2
        self.mpc.adopt_plan(None if plan is None else plan * (old_gain / self._gain(speed_mps)))

    @property
    def wheel_offset_rad(self) -> float:
        """b [rad]: how far the EPS's angle (measured and commanded) lies beside the road
        wheel's: the steady understeer fit's, from its readings in the tyres' linear range
        (0 unless ``understeer.corrects_offset``)."""
        config = self.config.understeer
        return self.understeer.linear_offset_rad if config.enabled and config.corrects_offset \
            else 0.0

    def model_wheel_angle(self, speed_mps: float, wheel_rad: float) -> float:
        """The EPS's wheel angle [rad] as the prediction model's (the filter's input): less
        the offset, over the gain."""
        return (wheel_rad - self.wheel_offset_rad) / self._gain(speed_mps)

    def wheel_angle_at(self, now_s: float, measured_rad: float, measured_at_s: float) -> float:
        """The wheel angle at ``now_s`` from one measured at ``measured_at_s`` (lag model)."""
        angle = measured_rad
        if now_s <= measured_at_s:
            return angle
        tau, theta = self.actuator.time_constant_s, self.dead_time_s
        for duration, command in self.history.applied_segments(measured_at_s, now_s, theta,
                                                               measured_rad):
            angle = lag_step(angle, command, duration, tau)
        return angle

    def step(self, now_s: float, error_state: np.ndarray, disturbance_mps2: float,
             steer_rad: float, steer_time_s: float, speed_mps: float, path: ReferencePath,
             s_m: float, last_command_rad: float,
             error_covariance: np.ndarray | None = None,
             bank_mps2: float = 0.0) -> LookaheadCycle:
        """Decide the command at ``now_s``; ``error_state`` = [e_y, de_y, e_psi, de_psi] at
        ``now_s``, ``s_m`` the car's arc length on ``path`` then, ``disturbance_mps2`` the
        filter's whole disturbance on de_y/dt and ``bank_mps2`` the bank's gravity in it,
        ``error_covariance`` the filter's (its 4 error rows, then its disturbances').
        Wheel angles and commands in and out are the EPS's (the car's plus the fitted offset
        :attr:`wheel_offset_rad`); the state and plan the model's."""
        theta = self.dead_time_s
        T, N = self.config.sample_time_s, self.config.horizon
        delta_now = self.wheel_angle_at(now_s, steer_rad, steer_time_s)
        gain = self._gain(speed_mps)
        # the EPS's angles (measured, commanded) less b are the car's; the car's over the
        # gain the model's
        offset = self.wheel_offset_rad
        z = np.empty(5)
        z[:4] = error_state
        z[STEER] = (delta_now - offset) / gain
        design = self.mpc.design_at(speed_mps)
        v = speed_mps
        segments = [(duration, command) for duration, command
                    in self.history.applied_segments(now_s, now_s + theta, theta, delta_now)
                    if duration > 0.0]
        # where the car is in each dead-time segment (at its start with the road's yaw
        # acceleration, whose segments take the road's yaw rate at both ends; else in its
        # middle), then at each stage: the road's curvature at all of them in one look-up
        ramps = design.model.road_yaw_acceleration
        durations = np.array([duration for duration, _ in segments])
        starts = np.cumsum(np.concatenate(([0.0], durations)))[:-1]
        if not ramps:
            starts = starts + 0.5 * durations
        at = np.concatenate((s_m + v * starts, s_m + v * theta + v * T * np.arange(N + 1)))
        yaw_rates = v * np.interp(at, path.s_m, path.curvature_1pm)
        half = 0.5 * max(v * T, 0.1)
        road_yaw_acc = v * v * (np.interp(at + half, path.s_m, path.curvature_1pm)
                                - np.interp(at - half, path.s_m, path.curvature_1pm)) / (2 * half)
        dists, yaw_dists = self._disturbances(now_s, z, yaw_rates, road_yaw_acc,
                                              disturbance_mps2, bank_mps2, design)
        for i, (duration, command) in enumerate(segments):
            step = self._segment(design.speed_mps, design.model, duration)
            z = step.step(z, (command - offset) / gain, yaw_rates[i], yaw_rates[i + int(ramps)],
                          dists[i], yaw_dists[i])
        r = yaw_rates[len(segments):]
        disturbance_mps2 = dists[len(segments):]
        yaw_disturbance = yaw_dists[len(segments):]
        cov = None
        if error_covariance is not None:
            cov = state_and_disturbance_covariance(error_covariance)
        result = self.mpc.solve(z, r, disturbance_mps2, (last_command_rad - offset) / gain,
                                speed_mps, cov, gain, offset, yaw_disturbance)
        if gain != 1.0 or offset != 0.0:
            margin = result.tube_margin
            result = result._replace(
                delta_feedback_rad=result.delta_feedback_rad * gain + offset,
                nominal_inputs=result.nominal_inputs * gain + offset,
                tube_margin=dataclasses.replace(margin,
                                                steering_rad=margin.steering_rad * gain))
        return LookaheadCycle(result, z, delta_now)

    def _disturbances(self, now_s: float, z_now: np.ndarray, yaw_rates: np.ndarray,
                      road_yaw_acc: np.ndarray, disturbance_mps2: float, bank_mps2: float,
                      design: LookaheadDesign) -> tuple[np.ndarray, np.ndarray]:
        """(d [m/s^2], m [rad/s^2]) at each look-up of ``yaw_rates`` (the dead-time segments,
        then stages 0..N), ``road_yaw_acc`` the road's yaw acceleration there [rad/s^2]: the
        tyre forecast's lateral and yaw-acceleration disturbances, once the fit has taken in
        where the car is (m zero without the forecast per axle)."""
        if not (self.config.tyre.enabled and math.isfinite(disturbance_mps2)):
            return np.full(yaw_rates.shape, disturbance_mps2), np.zeros(yaw_rates.shape)
        tyre_d = disturbance_mps2 - bank_mps2
        model = design.model
        gradient = self.understeer_gradient_rad_per_mps2
        if abs(gradient - self._gradient_at_fit) > _REFIT_GRADIENT:
            # the fit read the car against the model's old gain: what it took up of that
            # error is the gain's now, and would be counted twice
            self.tyres.reset()
            self._gradient_at_fit = gradient
        # the linear tyres' lateral acceleration now (the yaw-rate input of the car's own
        # position is the first look-up's, the nearest the law has)
        linear = float(model.Ca @ z_now + model.ca_r * yaw_rates[0])
        dt = now_s - self._fit_time_s
        self.tyres.update(linear, tyre_d, dt if math.isfinite(dt) else 0.0)
        self._fit_time_s = now_s
        demand = np.concatenate(([linear + tyre_d], design.speed_mps * yaw_rates - bank_mps2))
        if not (self.config.tyre.per_axle and model.road_yaw_acceleration):
            # the constant-curvature model's car turns with the road: no yaw moment to miss
            lumped = forecast_mps2(disturbance_mps2, demand, self.tyres)[1:]
            return lumped, np.zeros(lumped.size)
        car = self.mpc.vehicle
        d, m = axle_forecast(disturbance_mps2, demand,
                             np.concatenate(([road_yaw_acc[0]], road_yaw_acc)), self.tyres,
                             car.mass_kg, car.yaw_inertia_kgm2, car.cg_to_front_m,
                             car.cg_to_rear_m)
        return d[1:], m[1:]

    def _segment(self, grid_speed: float, model, duration_s: float) -> DiscreteLookahead:
        key = (grid_speed, round(duration_s / _SEGMENT_QUANTUM_S))
        step = self._segments.get(key)
        if step is None:
            if len(self._segments) > 4096:
                self._segments.clear()
            step = model.discrete(key[1] * _SEGMENT_QUANTUM_S)
            self._segments[key] = step
        return step


