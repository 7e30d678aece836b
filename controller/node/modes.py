"""The controller's operating modes and the state machine that moves between them.

    OFF       no valid inputs yet (or the path is not usable); the command is not enabled.
    STANDBY   every input fresh and valid, the driver has not requested engagement, or the
              driver took over (:mod:`controller.node.driver_override`; the reason says how)
              and has not let go of the engage request since.
    ACTIVE    engage requested and every input valid: the tube MPC steers.
    DEGRADED  ACTIVE, but an input went stale or invalid less than ``fault_time_s`` ago: the last
              nominal plan is held (through the limiter) while the input may come back.
    FAULT     an input stayed lost for ``fault_time_s``, the actuator reported a fault while
              ACTIVE, or the clock stepped back (no timer can be trusted: at once, from ACTIVE
              or DEGRADED); latched until the engage request drops.
    SHADOW    a shadow node (``NodeConfig.shadow``) with every input fresh and valid: the law
              runs as if ACTIVE, but the command is never enabled; the driver steers. A
              shadow node knows only OFF and SHADOW, whatever the engage request.

Transitions (evaluated once per control cycle):
    any -> STANDBY/OFF        the driver took over (brake, or hand torque held): STANDBY with
                              reason DRIVER_BRAKE or DRIVER_TORQUE (OFF if an input is invalid),
                              until the engage request drops; first of all, FAULT included
    OFF/STANDBY -> ACTIVE     inputs valid, engage requested (and seen off since the node
                              started: ENGAGE_HELD until then), the actuator Ready or Active and
                              the (not enabled) command already at the measured wheel angle,
                              unclamped (a wheel beyond the angle limit cannot be engaged)
    OFF -> STANDBY            inputs valid, no engage request
    STANDBY -> OFF            inputs invalid
    ACTIVE -> STANDBY/OFF     engage request dropped (OFF if an input is invalid too)
    ACTIVE -> DEGRADED        an input invalid
    ACTIVE -> FAULT           actuator fault, or the clock stepped back
    DEGRADED -> ACTIVE        inputs valid again within fault_time_s (engage still requested)
    DEGRADED -> FAULT         inputs still invalid after fault_time_s, or the clock stepped back
                              (a time before DEGRADED began counts as that too)
    DEGRADED -> STANDBY/OFF   engage request dropped
    FAULT -> STANDBY/OFF      engage request dropped (the only way out)

Whatever the mode, every command passes the one limiter; when not ACTIVE or DEGRADED the command
is not enabled and follows the measured wheel angle, so a mode change can never step the steering.
The values are those of the DBC's value tables for ``ControllerMode`` and ``FaultReason``.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple


class Mode(enum.IntEnum):
    OFF = 0
    STANDBY = 1
    ACTIVE = 2
    DEGRADED = 3
    FAULT = 4
    SHADOW = 5

    @property
    def steering(self) -> bool:
        """True where the controller's own command is enabled."""
        return self in _STEERING_MODES


#: Mode.steering's modes, a set made once: the property is read several times a cycle, and a
#: tuple of members looked up on the class each time costs four times as much
_STEERING_MODES = frozenset((Mode.ACTIVE, Mode.DEGRADED))


class FaultReason(enum.IntEnum):
    NONE = 0
    POSE_STALE = 1
    DYNAMICS_STALE = 2
    STEERING_STALE = 3
    DRIVER_REQUEST_STALE = 4
    E2E_ERROR = 5
    ACTUATOR_FAULT = 6
    PATH_END = 7
    SOLVER_FAILURE = 8
    OFF_PATH = 9
    POSE_INVALID = 10
    INTERNAL_ERROR = 11
    SPEED_OUT_OF_RANGE = 12  # no MPC speed point was prepared near the measured speed
    #: a time earlier than one already taken (or not a number): every ``now - last`` is wrong
    CLOCK_BACKWARDS = 13
    #: the driver's hand torque held above the threshold: released to STANDBY
    DRIVER_TORQUE = 14
    #: the driver pressed the brake: released to STANDBY
    DRIVER_BRAKE = 15
    #: the gyro disagrees with the pose's heading (controller.node.yaw_rate_check)
    YAW_RATE_IMPLAUSIBLE = 16
    #: the filter's estimate is not a number (a numerical fault): it starts again from a pose
    ESTIMATE_INVALID = 17
    #: the engage request was on when the node started (a restart while the driver held the
    #: switch): STANDBY until the driver lets go of it and presses it again
    ENGAGE_HELD = 18


class ModeInputs(NamedTuple):
    """What the state machine looks at in one cycle."""

    now_s: float
    problem: FaultReason  # NONE when every input is fresh and valid
    engage_requested: bool
    actuator_fault: bool
    #: the actuator is Ready/Active and the last command equals the measured angle, so that
    #: engaging cannot step the wheel; False unless the caller has checked
    ready_to_engage: bool = False
    #: the driver took over (DRIVER_TORQUE or DRIVER_BRAKE), NONE if not
    override: FaultReason = FaultReason.NONE
    #: a shadow node: SHADOW with valid inputs, else OFF
    shadow: bool = False


class ModeState(NamedTuple):
    mode: Mode = Mode.OFF
    reason: FaultReason = FaultReason.NONE
    degraded_since_s: float | None = None


def next_mode(state: ModeState, inputs: ModeInputs, fault_time_s: float) -> ModeState:
    """One transition of the state machine (pure)."""
    ok = inputs.problem is FaultReason.NONE
    if inputs.shadow:
        return ModeState(Mode.SHADOW) if ok else ModeState(Mode.OFF, inputs.problem)
    if inputs.override is not FaultReason.NONE:
        return ModeState(Mode.STANDBY, inputs.override) if ok else \
            ModeState(Mode.OFF, inputs.problem)
    if not inputs.engage_requested:
        return _idle(ok, inputs.problem)
    mode = state.mode
    if mode is Mode.FAULT:
        return state
    if mode is Mode.OFF or mode is Mode.STANDBY:
        engage = ok and inputs.ready_to_engage and not inputs.actuator_fault
        return ModeState(Mode.ACTIVE) if engage else _idle(ok, inputs.problem)
    if inputs.actuator_fault:
        return ModeState(Mode.FAULT, FaultReason.ACTUATOR_FAULT)
    if ok:
        return ModeState(Mode.ACTIVE)
    if inputs.problem is FaultReason.CLOCK_BACKWARDS:
        # DEGRADED's grace is a timer, and the clock that would end it cannot be trusted
        return ModeState(Mode.FAULT, FaultReason.CLOCK_BACKWARDS)
    since = state.degraded_since_s
    if mode is not Mode.DEGRADED or since is None:
        since = inputs.now_s
    elapsed = inputs.now_s - since
    if not elapsed >= 0.0:
        # a time before DEGRADED began (or NaN) would hold DEGRADED until the clock caught up
        return ModeState(Mode.FAULT, FaultReason.CLOCK_BACKWARDS)
    if elapsed >= fault_time_s:
        return ModeState(Mode.FAULT, state.reason if mode is Mode.DEGRADED else inputs.problem)
    reason = state.reason if mode is Mode.DEGRADED else inputs.problem
    return ModeState(Mode.DEGRADED, reason, since)


def _idle(ok: bool, problem: FaultReason) -> ModeState:
    """Not engaged: STANDBY with valid inputs, else OFF with the problem (made only when it is
    the answer: next_mode runs on the latency path, where it mostly stays ACTIVE)."""
    return ModeState(Mode.STANDBY) if ok else ModeState(Mode.OFF, problem)


@dataclass(frozen=True)
class NodeConfig:
    """Timing and supervision of the node.

    sample_time_s: control period [s]. stale_after_cycles: an input is fresh for this many of its
    own cycle times. fault_time_s: how long DEGRADED may last before FAULT [s].
    max_lateral_error_m: beyond this estimated |e_y| the car is off the path (fault) [m].
    path_end_margin_m: the controller stops steering this far before the path's end [m].
    solver_failures_to_fault: consecutive fallback cycles treated as a lost input (not by a
    shadow node, which steers nothing and keeps watching).
    offset_free: fold the estimated disturbance into the steady state (needs
    ``EstimatorParams.disturbance_state``).
    preview_in_qp: pass the preview's share into the QP, so that its rate constraint applies
    to the blended command of eq. 36 rather than to the feedback alone. Off by default: on the
    paper's 80 km/h lane change it doubled the robust controller's lateral error (1.06 m
    against 0.66 m) and took |a_y| over 0.4 g; the final limiter bounds the rate either way.
    estimate_max_age_s: a cycle takes the filter's estimate as it stands when the filter time
    is at most this much before the cycle [s] (a pose fused as it arrived, just before a
    data-triggered cycle), and predicts it to the cycle's time only when it is older: in 1 ms
    the error state moves by about a millimetre and a third of a milliradian at most, a tenth
    of the pose's noise, and the prediction would sit between the completing frame and the
    command. 0 always predicts.
    fuse_lateral_acceleration: pass the accelerometer's LatAccel to the estimator (its linear
    tyre model; with the disturbance state it tells a tyre-force error from a bank).
    yaw_rate_check_window_s, yaw_rate_check_sigmas, yaw_rate_check_poses: the gyro against
    the pose's heading change (:mod:`controller.node.yaw_rate_check`); poses 0 turns it off.
    max_pose_jump_m, pose_jump_latency_s: while steering, a position farther than
    max_pose_jump_m [m], plus the distance covered in pose_jump_latency_s [s] (a change of the
    pose's latency, which the arrival times it is predicted with do not see), from where the
    last pose, moved on at the measured speed, puts the car is refused (a localisation jump,
    or an old pose replayed): the pose goes stale, DEGRADED, FAULT. The pose's own noise is
    centimetres.
    shadow: run the law in SHADOW, never steering (:class:`Mode`): to compare the controller
    with the driver before it is allowed to steer.
    engage_needs_release: a node engages only once it has seen the engage request off since it
    started, so that a node restarted (a crash, the service's watchdog) while the driver holds
    the switch does not take the wheel by itself: STANDBY with ENGAGE_HELD until a new press.
    driver_torque_threshold_nm, driver_torque_time_s: the driver takes over when the hand
    torque on the steering wheel stays at or above the threshold [N m] for the time [s]
    (:mod:`controller.node.driver_override`); 1.5 N m is a firm hand, above the torque of hands
    resting on the wheel and below a production EPS's own override (the emulator's: 3 N m).
    eps_activation_timeout_s: while steering, an EPS that stays Ready this long [s] without
    going Active is refusing the commands (its own checks, a wheel angle it reads otherwise
    than it reports): ACTUATOR_FAULT, so that the node does not sit ACTIVE while nothing
    steers. The emulator's EPS is Active in the status frame after the first command it takes.
    """

    sample_time_s: float = 0.02
    stale_after_cycles: float = 3.0
    fault_time_s: float = 0.2
    max_lateral_error_m: float = 3.0
    path_end_margin_m: float = 5.0
    solver_failures_to_fault: int = 10
    offset_free: bool = False
    preview_in_qp: bool = False
    estimate_max_age_s: float = 0.001
    fuse_lateral_acceleration: bool = False
    driver_torque_threshold_nm: float = 1.5
    driver_torque_time_s: float = 0.1
    max_pose_jump_m: float = 1.0
    pose_jump_latency_s: float = 0.05
    yaw_rate_check_window_s: float = 0.2
    yaw_rate_check_sigmas: float = 6.0
    yaw_rate_check_poses: int = 3
    shadow: bool = False
    engage_needs_release: bool = True
    eps_activation_timeout_s: float = 0.2

    def __post_init__(self) -> None:
        for name in ("sample_time_s", "stale_after_cycles", "fault_time_s",
                     "max_lateral_error_m", "path_end_margin_m", "driver_torque_threshold_nm",
                     "driver_torque_time_s", "max_pose_jump_m", "yaw_rate_check_window_s",
                     "yaw_rate_check_sigmas", "eps_activation_timeout_s"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"NodeConfig.{name} must be a finite positive number, got {v!r}")
        age = self.estimate_max_age_s
        if (not isinstance(age, int | float) or isinstance(age, bool) or not math.isfinite(age)
                or not 0.0 <= age < self.sample_time_s):
            raise ValueError(f"NodeConfig.estimate_max_age_s must be in [0, sample_time_s), "
                             f"got {age!r}")
        if not isinstance(self.solver_failures_to_fault, int) or self.solver_failures_to_fault < 1:
            raise ValueError("NodeConfig.solver_failures_to_fault must be an integer >= 1")
        lag = self.pose_jump_latency_s
        if isinstance(lag, bool) or not isinstance(lag, int | float) or not 0.0 <= lag <= 1.0:
            raise ValueError(f"NodeConfig.pose_jump_latency_s must be in [0, 1] s, got {lag!r}")
        poses = self.yaw_rate_check_poses
        if isinstance(poses, bool) or not isinstance(poses, int) or not 0 <= poses <= 50:
            raise ValueError("NodeConfig.yaw_rate_check_poses must be an integer in [0, 50]")
