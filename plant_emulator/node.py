"""The plant emulator as a node on the vehicle bus: the core, with no bus inside.

:class:`PlantNode` is the car seen from the bus. ``advance(until_s)`` simulates up to a time and
returns the frames the car emitted meanwhile, each stamped with its simulated emission time;
``on_frame(msg, now_s)`` hands it a received frame. Time is simulated time in seconds from the
start of the run, kept internally as whole integration steps so that it never drifts.

The EPS's states and why it refuses a command are :mod:`plant_emulator.eps_states`.

A SteeringCommand is accepted only if the codec accepts it (CRC, an advancing alive counter,
length, range; with a key, its MAC and freshness, :mod:`dbc.secoc`: the node then also takes
the commands' freshness syncs, and authenticates its DriverRequest frames) and, when
SteerEnable = 1, the driver has engaged, the actuator is not faulty, |angle| <=
``command_angle_limit_rad`` and the command keeps to ``command_rate_limit_radps`` ("rate"
below) on the plant's clock (``now_s`` of :meth:`PlantNode.on_frame`):

* always: |angle - a| <= rate x (now - t), with a and t the angle and time of the last accepted
  enabled command (no bound before the first). A frame early by half a cycle may move half a
  step, frames at one time stamp add up to no step at all, a frame after a lost one may catch
  up the lost one's step, and no sequence of frames moves the command faster than the rate.
* and, unless the EPS is following that command (Active, at most ``command_timeout_s`` after
  it): |angle - wheel| <= rate x 2 command cycles, the wheel being the EPS's own angle. This is
  the check after a release, before the first command, in HoldOnTimeout and ReturnToCentre:
  the wheel has left the last command (or never had one), and however long the silence the
  command starts from where the wheel is. Two cycles: one step, and one for the controller's
  released frames following the *measured* angle (sensor noise, its own rate limit), from
  which the DBC lets its first enabled frame move a step.

A released frame's angle is never a reference. There is no tolerance beyond float rounding:
the wire carries whole quanta (2e-5 rad), so at 15 deg/s a step of 261 quanta per 20 ms cycle
(0.29908 deg) is accepted and one of 262 refused, as the controller's limiter sends them.
Everything else is rejected and counted by reason (:meth:`PlantNode.rejections`); rejected
commands also count in SteeringStatus.CmdRejectCount and set ActuatorFault to CommandRejected
(or NotEngaged), but for those that fail authentication, which are not the controller's. A
rejected command changes neither the reference nor its time. ActuatorFault keeps the latest
reason until the driver engages anew. A valid frame with SteerEnable = 0 is not a rejection:
it releases the wheel (Ready).

The ground truth (:class:`plant_emulator.ground_truth.GroundTruth`) never goes on the vehicle
bus: :meth:`PlantNode.ground_truth` and :meth:`PlantNode.pop_truth_samples` in the same
process, a side channel across processes (:mod:`plant_emulator.truth_sink`).

Shells (plant_emulator.shells): ``run_lockstep`` (simulated time, deterministic) and
``run_realtime`` (paced by the wall clock). Both stop on SIGINT/SIGTERM (when run in the main
thread), on a ``stop`` event, or after ``duration_s`` of simulated time.
"""

from __future__ import annotations

import copy
import heapq
import logging
import math
from collections import Counter
from dataclasses import dataclass, replace

import can

from dbc.codec import (
    SECOC_REJECTIONS,
    Decoded,
    Receiver,
    Rejected,
    Sender,
    VehicleDatabase,
    load_database,
)
from dbc.secoc import (
    AcceptedFreshness,
    FreshnessError,
    FreshnessReservation,
    SecOcReceiver,
    SecOcSender,
)
from plant_emulator.actuator import (
    ActuatorFaultMode,
    actuator_step,
    initial_actuator_state,
    road_wheel_angle_rad,
)
from plant_emulator.config import PlantConfig
from plant_emulator.driver import RouteFollower
from plant_emulator.eps_states import (
    FOLLOWING,
    ActuatorFaultCode,
    ActuatorMode,
    CommandRejection,
)
from plant_emulator.ground_truth import GroundTruth
from plant_emulator.sensors import (
    TrueMotion,
    driver_request_values,
    pose_values,
    steering_status_values,
    vehicle_dynamics_values,
)
from plant_emulator.vehicle import VehicleDynamics, VehicleState

COMMAND_MESSAGE = "SteeringCommand"
# Float tolerance of the limit checks, far below one quantum of the angle signal (2e-5 rad).
_LIMIT_TOL_RAD = 1e-9

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FrameVerdict:
    """What :meth:`PlantNode.on_frame` did with a frame.

    ``outcome``: "accepted" (a command to follow), "released" (a valid command with
    SteerEnable = 0), "synchronized" (a valid freshness sync of the commands), "rejected"
    (``reason`` is the codec's RejectReason name or the plant's CommandRejection name) or
    "ignored" (a known frame that is not for the plant).
    """

    outcome: str
    reason: str | None = None
    detail: str = ""


def _ticks(seconds: float, step_s: float, what: str) -> int:
    n = round(seconds / step_s)
    if abs(n * step_s - seconds) > 1e-6 * max(1.0, seconds):
        raise ValueError(f"{what} = {seconds} s is not a whole number of {step_s} s steps")
    return n


class PlantNode:
    """The car on the bus, without the bus: see the module docstring."""

    def __init__(self, config: PlantConfig, db: VehicleDatabase | None = None,
                 channel: str | None = None, key: bytes | None = None,
                 freshness: FreshnessReservation | None = None,
                 accepted: AcceptedFreshness | None = None) -> None:
        self._cfg = config
        self._db = db or load_database()
        self._dt = config.step_s
        #: with a key the EPS follows authenticated commands only and the driver's requests are
        #: authenticated (dbc.secoc); ``freshness`` keeps the requests' freshness across restarts
        #: and ``accepted`` the commands' taken
        self._tx = Sender(self._db, channel=channel,
                          authentication=None if key is None else SecOcSender(key, freshness))
        self._rx = Receiver(self._db, authentication=None if key is None
                            else SecOcReceiver(key, accepted))
        if freshness is not None and self._tx.authentication is not None:
            # the first block reserved now: a file that cannot hold it is refused at the start
            self._tx.authentication.peek("DriverRequest")
        self._rng = config.sensors.generator()
        self._speed = config.speed_hold
        #: the speed hold as it acts now: with the driver's brake when the pedal is pressed
        self._hold = self._speed
        self._vehicle_dynamics: VehicleDynamics | None = None
        #: the driver's hand torque on the steering wheel now [N m, left positive]
        self._torque_nm = 0.0
        driver = config.driver
        #: the driver's hands along a route where the EPS does not follow (else straight)
        self._route = RouteFollower(driver.route_x_m, driver.route_y_m,
                                    config.vehicle.wheelbase_m, driver.route_preview_s,
                                    config.actuator.angle_limit_rad) \
            if driver.route_x_m else None
        init = config.initial
        self._vehicle = VehicleState(init.x_m, init.y_m, init.yaw_rad, init.speed_mps, 0.0, 0.0)
        self._act = initial_actuator_state(config.actuator, self._dt)
        self._tick = 0
        self._processed_tick = -1

        self._mode = ActuatorMode.OFF
        self._fault = ActuatorFaultCode.NONE
        self._engaged = False
        # the last accepted enabled command: its angle [rad] and plant time [s]
        self._cmd_angle = 0.0
        self._last_cmd_s = -math.inf
        self._hold_angle = 0.0
        self._hold_since_s = 0.0
        self._reject_count = 0
        self._rejections: Counter[str] = Counter()
        self._ignored: Counter[str] = Counter()

        cmd = self._db.spec(COMMAND_MESSAGE)
        self._cmd_id = cmd.frame_id
        sync = self._db.sync_for(COMMAND_MESSAGE)
        self._sync_id = None if sync is None else self._db.spec(sync).frame_id
        if cmd.cycle_time_s is None:
            raise ValueError(f"the DBC gives {COMMAND_MESSAGE} no cycle time")
        self._cmd_cycle_s = cmd.cycle_time_s

        sens = config.sensors
        latency = {"VehicleDynamics": sens.dynamics_latency_s,
                   "SteeringStatus": sens.steering_latency_s,
                   "PosePosition": sens.pose_latency_s, "PoseHeading": sens.pose_latency_s,
                   "DriverRequest": sens.driver_latency_s}
        self._cycle_ticks: dict[str, int] = {}
        self._latency_ticks: dict[str, int] = {}
        for name, lat in latency.items():
            period = self._db.spec(name).cycle_time_s
            if period is None:
                raise ValueError(f"the DBC gives {name} no cycle time")
            self._cycle_ticks[name] = _ticks(period, self._dt, f"{name} cycle time")
            self._latency_ticks[name] = round(lat / self._dt)
        self._truth_ticks = _ticks(config.truth_period_s, self._dt, "truth_period_s")
        # what is due at each tick of the schedule's period (the frames in identifier order,
        # and whether a truth sample is), worked out once rather than a test a frame a tick
        period = math.lcm(self._truth_ticks, *self._cycle_ticks.values())
        self._schedule = [(tuple(name for name, every in self._cycle_ticks.items()
                                 if tick % every == 0), tick % self._truth_ticks == 0)
                          for tick in range(period)]
        self._pending: list[tuple[int, int, can.Message]] = []
        self._seq = 0
        self._truth: list[GroundTruth] = []

    # ----------------------------------------------------------------------------- queries
    @property
    def config(self) -> PlantConfig:
        return self._cfg

    @property
    def database(self) -> VehicleDatabase:
        return self._db

    @property
    def time_s(self) -> float:
        """Simulated time [s] the node has reached."""
        return self._tick * self._dt

    @property
    def command_cycle_s(self) -> float:
        """The SteeringCommand cycle time of the DBC [s]."""
        return self._cmd_cycle_s

    @property
    def mode(self) -> ActuatorMode:
        return self._mode

    @property
    def fault(self) -> ActuatorFaultCode:
        return self._fault

    @property
    def reject_count(self) -> int:
        """SteeringCommand frames rejected so far (not modulo 256)."""
        return self._reject_count

    def rejections(self) -> dict[str, int]:
        """Rejected frames by reason (RejectReason or CommandRejection names)."""
        return dict(self._rejections)

    def ignored(self) -> dict[str, int]:
        """Known frames not meant for the plant, by message name."""
        return dict(self._ignored)

    def is_command(self, msg: can.Message) -> bool:
        """Whether ``msg`` has the SteeringCommand identifier."""
        return msg.arbitration_id == self._cmd_id and not msg.is_extended_id

    def ground_truth(self) -> GroundTruth:
        """The true state now."""
        t = self.time_s
        act_p = self._cfg.actuator
        delta = road_wheel_angle_rad(self._act, act_p, t)
        v = self._vehicle
        out = self._dynamics().outputs(v, delta)

        def use(force: float, limit: float) -> float:
            return abs(force) / limit if limit > 0.0 else 1.0

        return GroundTruth(
            time_s=t, x_m=v.x_m, y_m=v.y_m, yaw_rad=v.yaw_rad, vx_mps=v.vx_mps,
            vy_mps=v.vy_mps, yaw_rate_radps=v.yaw_rate_radps,
            lat_accel_mps2=out.lat_accel_mps2,
            lat_specific_force_mps2=out.lat_specific_force_mps2,
            long_accel_mps2=out.long_accel_mps2,
            steer_angle_rad=delta, steer_angle_loop_rad=self._act.angle_rad,
            steer_rate_radps=self._act.rate_radps, command_angle_rad=self._cmd_angle,
            actuator_state=int(self._mode), actuator_fault=int(self._fault),
            engaged=self._engaged,
            slip_front_rad=out.slip_front_rad, slip_rear_rad=out.slip_rear_rad,
            lateral_force_front_n=out.lateral_force_front_n,
            lateral_force_rear_n=out.lateral_force_rear_n,
            friction_use_front=use(out.lateral_force_front_n, out.force_limit_front_n),
            friction_use_rear=use(out.lateral_force_rear_n, out.force_limit_rear_n),
        )

    def pop_truth_samples(self) -> list[GroundTruth]:
        """The ground-truth samples recorded (every ``truth_period_s``) since the last call."""
        samples, self._truth = self._truth, []
        return samples

    # ----------------------------------------------------------------------------- simulation
    def advance(self, until_s: float) -> list[can.Message]:
        """Simulate up to ``until_s`` [s] (rounded down to a step); return the frames emitted
        meanwhile, in emission order, each with ``timestamp`` = its simulated emission time.

        Frames are sampled at their cycle times (t = 0 included) and emitted their latency
        later. A time before the node's own returns only frames already due.
        """
        target = max(math.floor(until_s / self._dt + 1e-9), self._tick)
        while True:
            if self._processed_tick < self._tick:
                self._update_mode()
                self._sample()
                self._processed_tick = self._tick
            if self._tick >= target:
                break
            self._step()
            self._tick += 1
        due = []
        while self._pending and self._pending[0][0] <= target:
            due.append(heapq.heappop(self._pending)[2])
        return due

    def _update_mode(self) -> None:
        t = self.time_s
        act_p = self._cfg.actuator
        driver = self._cfg.driver
        engaged = driver.engaged(t)
        if engaged and not self._engaged:
            self._fault = ActuatorFaultCode.NONE  # a new engagement clears the latched reason
        self._engaged = engaged
        if driver.events:
            self._torque_nm = driver.steer_torque_nm(t)
            decel = driver.brake_decel_mps2(t)
            if decel != self._hold.brake_decel_mps2:
                self._hold = self._speed if decel == 0.0 else \
                    replace(self._speed, brake_decel_mps2=decel)
        if act_p.fault_active(ActuatorFaultMode.STUCK, t):
            self._mode, self._fault = ActuatorMode.FAULT, ActuatorFaultCode.STUCK
            return
        if not engaged:
            self._mode = ActuatorMode.OFF
            return
        if self._mode is ActuatorMode.OFF:
            self._mode = ActuatorMode.READY
        if self._driver_overrides() and self._mode in FOLLOWING:
            self._mode = ActuatorMode.READY
            self._latch(ActuatorFaultCode.DRIVER_OVERRIDE)
        if self._mode is ActuatorMode.ACTIVE and \
                t - self._last_cmd_s > act_p.command_timeout_s + 1e-9:
            self._mode = ActuatorMode.HOLD_ON_TIMEOUT
            self._fault = ActuatorFaultCode.COMMAND_TIMEOUT
            self._hold_angle, self._hold_since_s = self._act.angle_rad, t
        if self._mode is ActuatorMode.HOLD_ON_TIMEOUT and \
                t - self._hold_since_s >= act_p.hold_time_s - 1e-9:
            self._mode = ActuatorMode.RETURN_TO_CENTRE

    def _step(self) -> None:
        t = self.time_s
        act_p = self._cfg.actuator
        if self._mode is ActuatorMode.ACTIVE:
            target = self._cmd_angle
        elif self._mode is ActuatorMode.HOLD_ON_TIMEOUT:
            target = self._hold_angle
        elif self._mode is ActuatorMode.FAULT:
            target = self._act.angle_rad
        elif self._route is not None and self._mode is not ActuatorMode.RETURN_TO_CENTRE:
            v = self._vehicle  # Off and Ready: the driver steers along the route
            target = self._route.wheel_angle_rad(v.x_m, v.y_m, v.yaw_rad, v.vx_mps)
        else:  # Off and Ready (the driver holds straight), ReturnToCentre
            target = 0.0
        if self._torque_nm and self._mode is not ActuatorMode.FAULT:
            target += act_p.steer_compliance_radpnm * self._torque_nm
        # The wheel angle is held over the step (zero-order hold at the plant rate).
        delta = road_wheel_angle_rad(self._act, act_p, t)
        self._vehicle = self._dynamics().step_rk4(self._vehicle, delta, self._dt)
        self._act = actuator_step(self._act, target, act_p, t, self._dt)

    def _dynamics(self) -> VehicleDynamics:
        """The car's equations under the speed hold in force (built again when it changes)."""
        dynamics = self._vehicle_dynamics
        if dynamics is None or dynamics.speed is not self._hold:
            dynamics = VehicleDynamics(self._cfg.vehicle, self._cfg.road, self._hold)
            self._vehicle_dynamics = dynamics
        return dynamics

    def _emit(self, name: str, values: dict[str, float]) -> None:
        emit_tick = self._tick + self._latency_ticks[name]
        t = emit_tick * self._dt
        # an authenticated message's sync, when one is due, goes just before it
        try:
            frames = [*self._tx.sync_frames(name, timestamp=t),
                      self._tx.pack(name, values, timestamp=t)]
        except FreshnessError as exc:
            # the sender is failed from now on: its frames carry the last freshness value, which
            # the controller refuses, so it sees the car's requests go stale and lets go
            log.error("%s: %s", name, exc)
            frames = [self._tx.pack(name, values, timestamp=t)]
        for msg in frames:
            heapq.heappush(self._pending, (emit_tick, self._seq, msg))
            self._seq += 1

    def _sample(self) -> None:
        db, sens, rng = self._db, self._cfg.sensors, self._rng
        due, truth_due = self._schedule[self._tick % len(self._schedule)]
        if not due and not truth_due:
            return
        truth = self.ground_truth()
        if truth_due:
            self._truth.append(truth)
        motion = TrueMotion(truth.vx_mps, truth.yaw_rate_radps, truth.lat_specific_force_mps2,
                            truth.x_m, truth.y_m, truth.yaw_rad)
        # Fixed order (by identifier), so the random draws and the frame order repeat.
        if "VehicleDynamics" in due:
            self._emit("VehicleDynamics", vehicle_dynamics_values(db, motion, sens, rng))
        if "SteeringStatus" in due:
            self._emit("SteeringStatus", steering_status_values(
                db, self._act.angle_rad, self._act.rate_radps, int(self._mode),
                int(self._fault), self._reject_count, sens, rng))
        if "PosePosition" in due:
            # One sample, two frames; both counters advance once per sample, so they match.
            position, heading = pose_values(db, motion, sens, rng)
            self._emit("PosePosition", position)
            self._emit("PoseHeading", heading)
        if "DriverRequest" in due:
            self._emit("DriverRequest", driver_request_values(
                db, self._engaged, self._torque_nm, self._hold.brake_decel_mps2 > 0.0))

    # ----------------------------------------------------------------------------- commands
    def on_frame(self, msg: can.Message, now_s: float) -> FrameVerdict:
        """Take a received frame at simulated time ``now_s`` [s]; never raises on bad frames.

        An accepted command steers from the node's current step on. The frame is checked with
        its timestamp replaced by ``now_s``, so the codec's counter-resync rule runs on
        simulated time whatever the bus's time stamps.
        """
        # the commands' freshness sync is for an EPS with a key only
        sync = (msg.arbitration_id == self._sync_id and not msg.is_extended_id
                and self._rx.authentication is not None)
        if not (sync or self.is_command(msg)):
            spec = None if msg.is_extended_id else self._db.spec_by_id(msg.arbitration_id)
            if spec is not None:
                self._ignored[spec.name] += 1
                return FrameVerdict("ignored", None, spec.name)
        stamped = copy.copy(msg)
        stamped.timestamp = now_s
        result = self._rx.check(stamped)
        if isinstance(result, Rejected):
            self._rejections[result.reason.name] += 1
            # a frame that fails authentication is not the controller's command: counted here,
            # but neither in CmdRejectCount nor in ActuatorFault, which tell the controller about
            # its own (a forger must not overwrite a latched DriverOverride)
            if self.is_command(msg) and result.reason not in SECOC_REJECTIONS:
                self._reject_count += 1
                self._latch(ActuatorFaultCode.COMMAND_REJECTED)
            return FrameVerdict("rejected", result.reason.name, result.detail)
        if sync:
            return FrameVerdict("synchronized")
        return self._on_command(result, now_s)

    def _on_command(self, cmd: Decoded, now_s: float) -> FrameVerdict:
        act_p = self._cfg.actuator
        angle = cmd.values["SteerAngleCmd"]
        if cmd.values["SteerEnable"] < 0.5:
            if self._mode in FOLLOWING:
                self._mode = ActuatorMode.READY
            return FrameVerdict("released")
        if self._mode is ActuatorMode.FAULT:
            return self._reject(CommandRejection.ACTUATOR_FAULT, "actuator is stuck",
                                ActuatorFaultCode.STUCK)
        if self._mode is ActuatorMode.OFF:
            return self._reject(CommandRejection.NOT_ENGAGED, "the driver has not engaged",
                                ActuatorFaultCode.NOT_ENGAGED)
        if self._driver_overrides():
            return self._reject(CommandRejection.DRIVER_OVERRIDE,
                                f"the driver's torque {self._torque_nm:+.2f} N m is past the "
                                f"EPS's {act_p.driver_override_torque_nm:.2f} N m",
                                ActuatorFaultCode.DRIVER_OVERRIDE)
        if abs(angle) > act_p.command_angle_limit_rad + _LIMIT_TOL_RAD:
            return self._reject(CommandRejection.ANGLE_LIMIT,
                                f"|{angle:.6f}| rad > {act_p.command_angle_limit_rad:.6f} rad",
                                ActuatorFaultCode.COMMAND_REJECTED)
        too_fast = self._step_excess(angle, now_s)
        if too_fast:
            return self._reject(CommandRejection.STEP_LIMIT, too_fast,
                                ActuatorFaultCode.COMMAND_REJECTED)
        self._cmd_angle = angle
        self._last_cmd_s = now_s
        self._mode = ActuatorMode.ACTIVE
        return FrameVerdict("accepted")

    def _step_excess(self, angle: float, now_s: float) -> str:
        """Why an enabled command at ``angle`` [rad] and plant time ``now_s`` [s] steps too far,
        or "" if it does not; the rule is in the module docstring."""
        rate = self._cfg.actuator.command_rate_limit_radps
        # A frame stamped before the last accepted one (a clock gone back) gets no time at all;
        # before the first accepted command the time is infinite and the wheel alone limits.
        elapsed_s = max(0.0, now_s - self._last_cmd_s)
        allowed = rate * elapsed_s
        step = angle - self._cmd_angle
        if abs(step) > allowed + _LIMIT_TOL_RAD:
            return (f"step {step:+.6f} rad from the last accepted command {elapsed_s:.6f} s "
                    f"ago, allowed {allowed:.6f} rad")
        if self._mode is ActuatorMode.ACTIVE and \
                elapsed_s <= self._cfg.actuator.command_timeout_s + 1e-9:
            return ""  # the wheel follows that command
        # The wheel has stopped following it (released, holding, returning to centre): the
        # command starts from the wheel, however long ago the last one was.
        allowed = rate * 2.0 * self._cmd_cycle_s
        step = angle - self._act.angle_rad
        if abs(step) > allowed + _LIMIT_TOL_RAD:
            return f"step {step:+.6f} rad from the wheel, allowed {allowed:.6f} rad"
        return ""

    def _driver_overrides(self) -> bool:
        """Whether the driver's hands hold the wheel hard enough for the EPS to give it up."""
        return abs(self._torque_nm) >= self._cfg.actuator.driver_override_torque_nm

    def _reject(self, reason: CommandRejection, detail: str,
                fault: ActuatorFaultCode) -> FrameVerdict:
        self._rejections[reason.name] += 1
        self._reject_count += 1
        self._latch(fault)
        return FrameVerdict("rejected", reason.name, detail)

    def _latch(self, fault: ActuatorFaultCode) -> None:
        """Record the latest reason; a stuck actuator keeps reporting Stuck."""
        if self._fault is not ActuatorFaultCode.STUCK:
            self._fault = fault

