"""The controller node: frames in -> estimate -> solve -> limit -> frames out, every 20 ms.

:class:`ControllerCore` is the whole node without a bus or a clock: the caller hands it each
received frame with its arrival time (``on_frame``) and asks for a cycle in two halves: ``step``
returns the steering command, to be sent at once, and ``finish`` the rest (the status frame and
the cycle's record), so that nothing but the command lies between the completing frame and the
command on the bus. ``cycle`` is both halves for a caller without a deadline. The real-time shell
(:func:`controller.node.clock.run_loop`) and the harness's lockstep driver are the two callers; both
see the same behaviour.

One cycle:

1. check every input's freshness and validity (:mod:`controller.node.inputs`), the pose quality, the
   distance to the path and the end of the path;
2. move the mode state machine (:mod:`controller.node.modes`);
3. ACTIVE: predict the Kalman filter to now (unless it stands within
   ``NodeConfig.estimate_max_age_s`` of now, as after a pose fused on arrival) and ask the
   profile's steering law (:mod:`controller.law.steering_law`: the tubesteer MPC, or the paper's
   tube MPC with its preview); DEGRADED: hold the last plan; otherwise follow the measured
   wheel angle;
4. pass the request through the one limiter (:mod:`controller.law.limiter`), whatever happened;
5. pack SteeringCommand (``step`` ends here), then the record and ControllerStatus (``finish``).

Every time the core is handed (a frame's arrival, a cycle's, a send's) must be finite and no
earlier than the last it took: the freshness of the inputs, DEGRADED's fault time and the
limiter's rate step all compute ``now - last``, which a clock stepped back makes negative, fresh
and within every timeout for as long as the step. A time earlier than the last is a fault
(``FaultReason.CLOCK_BACKWARDS``: FAULT at once from ACTIVE or DEGRADED, latched as any fault);
every time taken before it is forgotten (the inputs are stale until they arrive again, the filter
starts anew) and the core carries on from the earlier time. A time that is not a number is the
same fault; the frame that came with it is dropped, the cycle runs at the last good time.

A pose is two frames with one counter, taken at the arrival of its first half (the position), or
at a later measurement's time if one was fused between the halves.
The position is projected on the path, the preview points' starting segments are found and the
filter is predicted to it as soon as it arrives; the heading, which completes the pose, then only
has to be fused.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable

import can
import numpy as np

from controller.law.limiter import LimitedCommand, limit
from controller.law.mpc import TubeMpc
from controller.law.mpc_result import MpcResult
from controller.law.path import Projection, ReferencePath
from controller.law.steering_law import CycleInputs, SteeringLaw
from controller.node.actuator import DeadTimeLog, EpsActivation, EpsStatus, follows
from controller.node.cycle_record import CycleRecord, Decision, decision_fields
from controller.node.driver_override import DriverRequestState
from controller.node.heading_bias import HeadingBias
from controller.node.identity import controller_info
from controller.node.inputs import InputMonitor
from controller.node.modes import FaultReason, Mode, ModeInputs, ModeState, next_mode
from controller.node.params import ControllerParams, profile_defaults
from controller.node.pose_input import POSE_STATUS_INVALID, PoseInput
from controller.node.pose_jump import pose_jumped
from controller.node.pose_latency import PoseLatency
from controller.node.profile_law import steering_law
from controller.node.status_frame import StatusValues
from controller.node.yaw_rate_check import YawRateCheck, YawRateCheckConfig
from dbc.codec import Decoded, Receiver, Rejected, Sender, VehicleDatabase, load_database
from dbc.secoc import AcceptedFreshness, SecOcReceiver, SecOcSender


def _runs_law(mode: Mode) -> bool:
    """Whether the steering law decides in ``mode`` (steering, or in the shadow of a driver)."""
    return mode.steering or mode is Mode.SHADOW


class ControllerCore:
    """The node's state and logic; no bus, no clock (see the module docstring)."""

    def __init__(self, path: ReferencePath, setup: ControllerParams | None = None,
                 db: VehicleDatabase | None = None, mpc: TubeMpc | None = None,
                 authentication: SecOcSender | None = None,
                 accepted: AcceptedFreshness | None = None) -> None:
        self.setup = setup or profile_defaults()
        self.path = path
        self.db = db or load_database()
        wire = next(s for s in self.db.spec("SteeringCommand").signals
                    if s.name == "SteerAngleCmd")
        lim = self.setup.limits
        largest = lim.max_angle_quanta * lim.quantum_rad  # the largest command the gate passes
        if abs(lim.quantum_rad - wire.scale) > 1e-15 or largest > wire.maximum:
            raise ValueError(f"limits.quantum_rad {lim.quantum_rad} and max_angle_rad "
                             f"{lim.max_angle_rad} must fit the DBC's SteerAngleCmd (scale "
                             f"{wire.scale}, max {wire.maximum})")
        # with a key the driver's requests are taken authenticated only (dbc.secoc); with the
        # record of what was taken, a restart does not open the node to a replay
        self._rx = Receiver(self.db, authentication=None if authentication is None
                            else SecOcReceiver(authentication.key, accepted))
        #: with a key the commands are authenticated (dbc.secoc); the shell reads the key file
        self._tx = Sender(self.db, authentication=authentication)
        self._status_values = StatusValues(self.db)
        self.monitor = InputMonitor(self.db, self.setup.node.stale_after_cycles)
        #: the profile's steering law (``mpc``: the paper profile's TubeMpc, built if not given)
        self.law: SteeringLaw = steering_law(self.setup, mpc)
        #: the localisation's latency: believed, or learnt while the car drives
        self.pose_latency = PoseLatency(self.setup.estimator, self.setup.pose_latency)
        self.estimator = self.pose_latency.filter(self.setup.vehicle, self.setup.estimator)
        #: the pose heading's bias, taken off every heading: 0, or learnt while the car drives
        self.heading_bias = HeadingBias(self.setup.heading_bias)
        self.mode = ModeState()
        self.counts: Counter = Counter()
        self.last_sent_rad = 0.0
        self._last_sent_s: float | None = None
        #: the latest time taken [s, the caller's clock]: an earlier one is a clock fault
        self._latest_s = -math.inf
        #: a clock fault seen since the last cycle, for that cycle's mode machine
        self._clock_fault = False
        self._speed_mps = math.nan
        self._yaw_rate = math.nan
        self._lat_accel = math.nan
        self._steer_meas = math.nan
        self._steer_time_s = math.nan
        self._eps = EpsStatus()
        self._eps_activation = EpsActivation(self.setup.node.eps_activation_timeout_s)
        self.driver = DriverRequestState(self.setup.node.engage_needs_release)
        self.pose = PoseInput(path, self.setup.preview)
        self._plan_hold: list[float] = []
        self._fallbacks_in_row = 0
        self.last_record: CycleRecord | None = None
        self._pending: Decision | None = None
        node = self.setup.node
        #: the gyro against the pose's heading (model-free; fed off the latency path)
        self.yaw_check = YawRateCheck(YawRateCheckConfig(
            node.yaw_rate_check_window_s, node.yaw_rate_check_sigmas,
            node.yaw_rate_check_poses))
        self._check_pose: tuple[float, float, float, Projection] | None = None
        #: ControllerInfo's values, sent with the status of every ``_info_every``-th cycle (1 s)
        self._info = controller_info(self.setup)
        self._info_every = max(1, round(1.0 / self.setup.node.sample_time_s))
        self._finished = 0
        self._dead_time_log = DeadTimeLog(self.law.dead_time_s, self.setup.actuator.dead_time_s)
        # the path builds its per-hint search windows on first use: here, not in the loop
        path.project(float(path.x_m[0]), float(path.y_m[0]), 0, self.setup.preview.window_m)
        self._handlers = {
            "VehicleDynamics": self._on_dynamics, "SteeringStatus": self._on_steering,
            "DriverRequest": self._on_driver, "PosePosition": self._on_position,
            "PoseHeading": self._on_heading,
        }

    def prepare(self, speeds_mps: list[float] | None = None) -> int:
        """Build the MPC's speed points before the loop starts; returns how many are built
        (a model car the tubesteer law moves to later has its own built after a cycle's
        command, when first met)."""
        return self.law.prepare(speeds_mps)

    # ---- frames in ---------------------------------------------------------------------------
    def on_frame(self, msg: can.Message, now_s: float) -> None:
        """Check and take in one received frame; never raises (a handler error is counted)."""
        try:
            if self._take_time(now_s):
                self._on_frame(msg, now_s)
        except Exception:  # a bad frame must not take the node down
            self.counts["frame_errors"] += 1

    def _on_frame(self, msg: can.Message, now_s: float) -> None:
        result = self._rx.check(msg)
        if isinstance(result, Rejected):
            self.monitor.refused(result, now_s)
            return
        handler = self._handlers.get(result.name)
        if handler is None:
            self.counts["ignored_frames"] += 1
            return
        handler(result, now_s)

    def _on_dynamics(self, d: Decoded, now_s: float) -> None:
        self.monitor.accepted(d, now_s)
        self._speed_mps = d.values["VehicleSpeed"]
        self._yaw_rate = d.values["YawRate"]
        self._lat_accel = d.values["LatAccel"]
        self.yaw_check.on_yaw_rate(now_s, self._yaw_rate)
        self.pose_latency.on_yaw_rate(now_s, self._yaw_rate)
        kappa = self._curvature()
        if self._speed_mps > 0.0:
            self.estimator.update_yaw_rate(now_s, self._yaw_rate, self._speed_mps, kappa)
            if math.isfinite(self._steer_meas):
                # the wheel when the car had this acceleration, not when it was last measured:
                # at 15 deg/s a 20 ms old angle is 0.3 deg, about 0.4 m/s^2 of tyre force
                wheel = self.law.wheel_angle_at(now_s, self._steer_meas, self._steer_time_s)
                self._learn(self.law.observe_motion, now_s, self._speed_mps, self._yaw_rate,
                            self._lat_accel, wheel)
                if self.setup.node.fuse_lateral_acceleration:
                    self.estimator.update_lateral_acceleration(
                        now_s, self._lat_accel, self._speed_mps, kappa,
                        self.law.model_wheel_angle(self._speed_mps, wheel))

    def _on_steering(self, d: Decoded, now_s: float) -> None:
        self.monitor.accepted(d, now_s)
        self._steer_meas = d.values["SteerAngleMeas"]
        self._steer_time_s = now_s
        self._eps = EpsStatus(int(d.values["ActuatorState"]), int(d.values["ActuatorFault"]))

    def _on_driver(self, d: Decoded, now_s: float) -> None:
        self.monitor.accepted(d, now_s)
        self.driver.take(bool(d.values["EngageRequest"]), bool(d.values["BrakePressed"]),
                         d.values["DriverSteerTorque"])

    def _on_position(self, d: Decoded, now_s: float) -> None:
        x, y = d.values["PoseX"], d.values["PoseY"]
        node = self.setup.node
        if self.mode.mode.steering and pose_jumped(
                x, y, now_s, self.pose.xy_psi, self.pose.time_s, self._speed_mps,
                node.max_pose_jump_m, node.pose_jump_latency_s):
            # refused, as a frame the codec refuses: the pose goes stale, DEGRADED, FAULT
            self.counts["pose_jumps"] += 1
            self.pose.drop_position()
            return
        self.monitor.accepted(d, now_s)
        # projected now, not when the heading completes the pose: off the latency path; the
        # car is ahead of where the pose was taken by what it covered in the latency
        speed = self._speed_mps if math.isfinite(self._speed_mps) else 0.0
        pos = self.pose.position(d.counter, x, y, now_s, self.pose_latency.ahead_m(speed))
        self.pose_latency.expect_pose(now_s)
        # the pose's time is its first half's: the filter is predicted to it now (with the
        # curvature where the car is), so that the heading only has to be fused
        self._predict(now_s, pos.curvature_1pm)

    def _on_heading(self, d: Decoded, now_s: float) -> None:
        measured = d.values["PoseHeading"]
        psi = measured - self.heading_bias.bias_rad
        pos = self.pose.heading(d.counter, psi, int(d.values["PoseStatus"]))
        if pos is None:
            # the two halves of a pose carry one counter; an orphan heading is not a pose
            self.counts["pose_unpaired"] += 1
            return
        self.monitor.accepted(d, now_s)
        proj = pos.projection
        if self.pose.status == POSE_STATUS_INVALID:
            self.heading_bias.interrupt()
            return
        self._check_pose = (pos.t_s, measured, d.values["PoseStdDevHeading"], proj)
        # the pose's time is its position frame's, or that of a measurement fused since (a yaw
        # rate that came between the two halves, at most a frame time later): never before a
        # fused measurement, which would make the pose a reordered one, refused as too old
        # (a late pose's filter puts every measurement in its place itself)
        pose_time = pos.t_s
        filter_time = self.estimator.time_s
        if pose_time < filter_time <= now_s and not self.pose_latency.late:
            pose_time = filter_time
        p = self.setup.estimator
        std_ey, std_epsi = self.pose.error_stds(
            d.values["PoseStdDevXY"] or p.pose_lateral_error_std_m,
            d.values["PoseStdDevHeading"] or p.pose_heading_error_std_rad)
        self.estimator.update_pose(pose_time, proj.lateral_error_m, proj.heading_error_rad(psi),
                                   e_y_std_m=std_ey, e_psi_std_rad=std_epsi)

    def ready(self) -> bool:
        """True once the frames that complete a cycle's inputs (a new pose) have arrived."""
        return self.pose.new

    # ---- one cycle ---------------------------------------------------------------------------
    def step(self, now_s: float) -> list[can.Message]:
        """The urgent half of the cycle at ``now_s`` [s]: returns [SteeringCommand], with a key
        preceded by its freshness sync when one is due (:mod:`dbc.secoc`).

        Send it at once, then call :meth:`finish` for the status frame and the record. Never
        raises: an unexpected error inside the cycle latches FAULT (INTERNAL_ERROR) and the
        command, not enabled, follows the measured wheel angle through the limiter.
        """
        now_s = self._cycle_time(now_s)
        try:
            return self._step(now_s)
        except Exception:  # the barrier: a node must not die mid-drive
            self._internal_error()
            command, frames = self._hold_wheel(now_s)
            # the status still goes out, and says why the command is not enabled
            self._pending = self._decision(now_s, command)
            return frames

    def _follow_model_vehicle(self, now_s: float) -> None:
        """The filter's model moved to the law's, once the law has moved its model to the car
        it has learnt (the held wheel angle as the new model's, where one was measured)."""
        vehicle = self.law.model_vehicle
        if vehicle == self.estimator.vehicle:
            return
        wheel = math.nan
        if math.isfinite(self._steer_meas):
            wheel = self.law.model_wheel_angle(self._speed_mps, self.law.wheel_angle_at(
                now_s, self._steer_meas, self._steer_time_s))
        self.estimator.set_vehicle(vehicle, wheel)

    def _learn(self, learn: Callable[..., object], *args: object) -> None:
        """``learn(*args)``: what the node learns is not worth a fault (the learner keeps
        what it had), an error is counted as a learning error."""
        try:
            learn(*args)
        except Exception:
            self.counts["learning_errors"] += 1

    def finish(self, now_s: float) -> list[can.Message]:
        """The rest of the cycle :meth:`step` began: sets ``last_record`` and returns
        [ControllerStatus], and once a second ControllerInfo after it ([] if no cycle is
        pending). Never raises (as :meth:`step`)."""
        pending, self._pending = self._pending, None
        if self._check_pose is not None:  # after the command: neither is urgent
            arrived_s, psi, std, proj = self._check_pose
            self.yaw_check.on_pose(arrived_s - self.pose_latency.latency_s, psi, std)
            self._check_pose = None
            self._learn(self.pose_latency.on_pose, arrived_s, psi)
            # a stale speed and acceleration are none (the stretch ends)
            speed = self._speed_mps if self.monitor.fresh("VehicleDynamics", arrived_s) \
                else math.nan
            self._learn(self.heading_bias.on_pose, arrived_s, proj, psi, speed,
                        self._lat_accel, self.estimator.vehicle)
        if pending is None:
            return []
        fields = decision_fields(pending)
        self._learn(self.law.observe, self._steer_meas, self._steer_time_s,
                    follows(self.mode.mode.steering, self._eps, self.driver.torque_nm,
                            self.setup.node.driver_torque_threshold_nm))
        self._learn(self._follow_model_vehicle, now_s)  # the filter keeps its model if not
        try:
            fields["dead_time_s"] = self._dead_time_log(self.law.dead_time_s)
            fields["pose_latency_s"] = self.pose_latency.latency_s
            fields["heading_bias_rad"] = self.heading_bias.bias_rad
            fields["understeer_gradient_rad_per_mps2"] = \
                self.law.understeer_gradient_rad_per_mps2
            model = self.law.model_vehicle
            fields["model_understeer_gradient_rad_per_mps2"] = \
                model.understeer_gradient_rad_per_mps2
            fields["model_yaw_inertia_kgm2"] = model.yaw_inertia_kgm2
            state, covariance = self.estimator.estimate()
            record = CycleRecord(**fields, estimate=state[:4].copy(),
                                 covariance_diag=np.diag(covariance)[:4].copy())
            self.last_record = record
            frames = [self._status_frame(record, now_s)]
            if self._finished % self._info_every == 0:
                frames.append(self._tx.pack("ControllerInfo", self._info, timestamp=now_s))
            self._finished += 1
            return frames
        except Exception:
            self._internal_error()
            # the cycle is still recorded (so no log repeats the last one), without estimate
            unknown = np.full(4, math.nan)
            self.last_record = CycleRecord(**fields, estimate=unknown,
                                           covariance_diag=unknown.copy())
            return []

    def cycle(self, now_s: float) -> list[can.Message]:
        """:meth:`step` and :meth:`finish` at once, for a caller without a deadline."""
        return self.step(now_s) + self.finish(now_s)

    # ---- the clock ---------------------------------------------------------------------------
    def _take_time(self, now_s: float) -> bool:
        """Take ``now_s`` [s] as the latest time; False if it cannot be used (not finite).

        A time earlier than the latest is a clock fault for the next cycle: the core starts a
        new time line at ``now_s`` (:meth:`_restart_time_line`) and takes it.
        """
        if math.isfinite(now_s) and now_s >= self._latest_s:
            self._latest_s = now_s
            return True
        self.counts["clock_backwards"] += 1
        self._clock_fault = True
        if not math.isfinite(now_s):
            return False
        self._restart_time_line(now_s)
        return True

    def _cycle_time(self, now_s: float) -> float:
        """The time a cycle (or the last frame) runs at: ``now_s`` once taken, else, for a time
        that is not a number, the latest good one (0 before any)."""
        if self._take_time(now_s):
            return now_s
        return self._latest_s if math.isfinite(self._latest_s) else 0.0

    def _restart_time_line(self, now_s: float) -> None:
        """Forget every time taken on a clock that stepped back to ``now_s`` [s]."""
        self._latest_s = now_s
        # each input is stale until it arrives again, rather than fresh until the clock is back
        self.monitor.forget()
        # the torque's hold time was taken on the old time line too
        self.driver.restart_time_line()
        # the filter's time, the pose half and the plan are all on the old time line
        self.estimator.reset()
        self.pose.forget_times()
        self.yaw_check.reset()
        self.pose_latency.reset()
        self.heading_bias.reset()
        self._check_pose = None
        self.law.reset()
        self._plan_hold = []
        self._fallbacks_in_row = 0
        self._steer_time_s = now_s
        self._eps_activation.reset()
        if self._last_sent_s is not None:
            # the last command left at the latest at the new "now": the next one is measured
            # from here, so it moves no more than the time that really passed allows
            self._last_sent_s = now_s

    def _internal_error(self) -> None:
        self.counts["internal_errors"] += 1
        self.mode = ModeState(Mode.FAULT, FaultReason.INTERNAL_ERROR)
        self.law.reset()
        self._plan_hold = []
        self._pending = None

    def _step(self, now_s: float) -> list[can.Message]:
        cfg = self.setup.node
        self.pose.new = False
        self._pending = None
        if self._last_sent_s is None and math.isfinite(self._steer_meas):
            self.last_sent_rad = self._steer_meas
        problem = self._problem(now_s)
        actuator_fault = self._eps.faulted
        ready = False
        steering = self.mode.mode.steering
        if math.isfinite(self._steer_meas) and self._eps.ready:
            # whether engaging would step the wheel matters only to a mode that may engage
            # (next_mode reads it in OFF and STANDBY alone): a steering cycle skips the gate
            if not steering:
                # the measured angle as it is, not as the limiter would clamp it: a wheel
                # beyond the angle limit is beyond every command, and engaging there would
                # step it to the limit; the driver brings it back within reach first
                ready = (abs(self.last_sent_rad - self._steer_meas)
                         <= self.setup.limits.max_step_rad + 1e-12)
        elif steering and problem is FaultReason.NONE:
            # steering, and the actuator stopped following (off, holding, returning to centre)
            problem = FaultReason.ACTUATOR_FAULT
        if self._eps_activation.refusing(now_s, steering, self._eps) and \
                problem is FaultReason.NONE:
            problem = FaultReason.ACTUATOR_FAULT  # steering, and the EPS still Ready
        # the EPS's own override while it followed this controller: the driver has the wheel
        # (the code is the EPS's latest reason, latched: it counts while the EPS has let go)
        eps_override = steering and self._eps.gave_way_to_driver
        released_by = self.driver.step(now_s, cfg.driver_torque_threshold_nm,
                                       cfg.driver_torque_time_s, eps_override)
        before = self.mode.mode
        self.mode = next_mode(self.mode, ModeInputs(now_s, problem, self.driver.engage,
                                                    actuator_fault, ready, released_by,
                                                    cfg.shadow),
                              cfg.fault_time_s)
        mode = self.mode.mode
        if mode != before:
            self.counts[f"mode_{before.name}_to_{mode.name}"] += 1
        if _runs_law(before) and not _runs_law(mode):
            # an old plan must not be shifted into a later engagement
            self.law.reset()
            self._plan_hold = []

        feedback = preview = math.nan
        result: MpcResult | None = None
        disturbance = 0.0
        solver_trouble = (mode is Mode.DEGRADED
                          and self.mode.reason is FaultReason.SOLVER_FAILURE)
        if mode is Mode.ACTIVE or mode is Mode.SHADOW or solver_trouble:
            # a solver in trouble keeps being asked: its own fallback is the held plan
            age = now_s - self.estimator.time_s
            if not 0.0 <= age <= cfg.estimate_max_age_s:
                self._predict(now_s)
            decision = self.law.decide(self._cycle_inputs(now_s))
            requested, feedback = decision.requested_rad, decision.feedback_rad
            preview, disturbance = decision.preview_rad, decision.disturbance_mps2
            result = decision.result
            if decision.preview_failed:
                self.counts["preview_errors"] += 1
            self._fallbacks_in_row = self._fallbacks_in_row + 1 if result.fallback else 0
            self.counts["fallbacks"] += int(result.fallback)
            self._plan_hold = decision.plan_hold
        elif mode is Mode.DEGRADED:
            # hold the plan: the rest of the last nominal input sequence, then its last value
            requested = self._plan_hold.pop(0) if len(self._plan_hold) > 1 else (
                self._plan_hold[0] if self._plan_hold else self.last_sent_rad)
        else:
            self._fallbacks_in_row = 0
            requested = self._steer_meas if math.isfinite(self._steer_meas) else 0.0

        if mode is Mode.SHADOW:
            # the plan is recorded, the wheel is the driver's: the command follows it
            command = self._limit(self._steer_meas if math.isfinite(self._steer_meas) else 0.0,
                                  now_s)
        else:
            command = self._limit(requested, now_s)
        self.counts["cycles"] += 1
        self.counts["angle_clipped"] += int(command.angle_clipped)
        self.counts["rate_clipped"] += int(command.rate_clipped)
        self.counts["non_finite_requests"] += int(command.non_finite)
        frames = self._command_frames(mode.steering, command.angle_rad, now_s)
        self._pending = self._decision(now_s, command, requested, feedback, preview,
                                       disturbance, result)
        return frames

    def _cycle_inputs(self, now_s: float) -> CycleInputs:
        if self.law.uses_covariance:
            state, covariance = self.estimator.estimate()
        else:
            state, covariance = self.estimator.state(), None
        return CycleInputs(now_s, state, covariance, self.estimator.params.disturbance_dim,
                           self._speed_mps, self.path, self.pose.projection, self.pose.xy_psi,
                           self.pose.preview_hints, self.pose.arc_length_m,
                           self.pose.curvature_1pm, self._steer_meas, self._steer_time_s,
                           self.last_sent_rad)

    def _decision(self, now_s: float, command: LimitedCommand, requested: float = math.nan,
                  feedback: float = math.nan, preview: float = math.nan,
                  disturbance: float = 0.0, result: MpcResult | None = None) -> Decision:
        """What the cycle decided, kept for :meth:`finish` (the CycleRecord but its estimate):
        the values as they are now, made into the record's fields only there, after the
        command has gone out."""
        return (now_s, self.mode, command, requested, feedback, preview, self._speed_mps,
                self._curvature(), disturbance, result, self._steer_meas)

    def mark_sent(self, t_s: float) -> None:
        """The shell tells when the cycle's command actually left (same clock as ``now_s``).

        The next command's rate step is then measured from the send, not from the start of
        the cycle, so that a slow cycle followed by a fast one cannot exceed the rate at the
        actuator: the next frame leaves at least ``now - t_s`` after this one. A send time
        that is not a number lets the next command not move at all (the limiter's rule for an
        unknown elapsed time); an earlier one than the core has seen is a clock fault.
        """
        self._last_sent_s = t_s if self._take_time(t_s) else math.nan

    def _limit(self, requested: float, now_s: float) -> LimitedCommand:
        """The one gate, with the time since the last command sent (rate over time)."""
        elapsed = None if self._last_sent_s is None else now_s - self._last_sent_s
        command = limit(requested, self.last_sent_rad, self.setup.limits, elapsed_s=elapsed)
        self.last_sent_rad = command.angle_rad
        self._last_sent_s = now_s
        if self.mode.mode.steering:
            # the actuator follows an enabled command (the tubesteer law replays its dead time)
            self.law.sent(now_s, command.angle_rad)
        return command

    def _problem(self, now_s: float) -> FaultReason:
        cfg = self.setup.node
        if self._clock_fault:
            # seen once, by the first cycle after it: FAULT if steering (modes.next_mode)
            self._clock_fault = False
            return FaultReason.CLOCK_BACKWARDS
        stale = self.monitor.stale(now_s)
        if stale is not FaultReason.NONE:
            return stale
        if self.pose.status == POSE_STATUS_INVALID:
            return FaultReason.POSE_INVALID
        if self.yaw_check.implausible:
            return FaultReason.YAW_RATE_IMPLAUSIBLE
        if not self.estimator.initialised or self.pose.projection is None:
            return FaultReason.POSE_STALE
        if not self.estimator.finite:
            return FaultReason.ESTIMATE_INVALID
        if self._fallbacks_in_row >= cfg.solver_failures_to_fault and not cfg.shadow:
            # (a shadow node steers nothing: its fallbacks are recorded, and it keeps watching)
            return FaultReason.SOLVER_FAILURE
        proj = self.pose.projection
        if proj.s_m >= self.path.length_m - cfg.path_end_margin_m or proj.off_end:
            return FaultReason.PATH_END
        if not abs(self.estimator.lateral_error_m) <= cfg.max_lateral_error_m:
            return FaultReason.OFF_PATH
        if not self._speed_mps > 0.0:
            return FaultReason.DYNAMICS_STALE
        if not self.law.covers(self._speed_mps):
            return FaultReason.SPEED_OUT_OF_RANGE
        return FaultReason.NONE

    def _curvature(self) -> float:
        return self.pose.curvature_1pm

    def _predict(self, now_s: float, curvature_1pm: float | None = None) -> None:
        if math.isfinite(self._steer_meas):
            steer = self.law.wheel_angle_at(now_s, self._steer_meas, self._steer_time_s)
        else:
            steer = self.last_sent_rad
        speed = self._speed_mps if math.isfinite(self._speed_mps) else 0.0
        kappa = self._curvature() if curvature_1pm is None else curvature_1pm
        self.estimator.predict_to(now_s, speed, kappa, self.law.model_wheel_angle(speed, steer))

    # ---- frames out --------------------------------------------------------------------------
    def _status_frame(self, rec: CycleRecord, now_s: float) -> can.Message:
        return self._tx.pack("ControllerStatus", self._status_values(rec), timestamp=now_s)

    def shutdown_frames(self, now_s: float) -> list[can.Message]:
        """The last frames on leaving: not enabled, the wheel left where it is."""
        return self._hold_wheel(self._cycle_time(now_s))[1]

    def _hold_wheel(self, now_s: float) -> tuple[LimitedCommand, list[can.Message]]:
        """A command that is not enabled and follows the measured wheel angle, limited."""
        hold = self._steer_meas if math.isfinite(self._steer_meas) else self.last_sent_rad
        command = self._limit(hold, now_s)
        return command, self._command_frames(False, command.angle_rad, now_s)

    def _command_frames(self, enable: bool, angle_rad: float, now_s: float
                        ) -> list[can.Message]:
        """The SteeringCommand of a limited angle, after its freshness sync if one is due."""
        frames = self._tx.sync_frames("SteeringCommand", timestamp=now_s)
        frames.append(self._tx.pack("SteeringCommand", {
            "SteerEnable": int(enable), "SteerAngleCmd": angle_rad}, timestamp=now_s))
        return frames

