"""The controller node (issue 4): modes, input supervision and the steering limits, frame by frame.

Most tests drive :class:`controller.node.core.ControllerCore` directly with explicit times: a
scripted car (:mod:`node_script`) packs each 20 ms cycle's frames, the core takes them with their
time stamps and steps 2 ms after the pose pair, as the real-time loop does when the pose
completes a cycle's inputs. Every frame the core sends is decoded with a
:class:`dbc.codec.Receiver` and checked on every cycle of every test (:meth:`Bench._step`):
valid E2E, |angle| <= 25 deg, |step| <= 15 deg/s * 20 ms, the enable bit set exactly in ACTIVE
and DEGRADED, the status frame's mode and fault reason those of the cycle's record, and every
mode change one that :mod:`controller.node.modes` documents. One test runs the node on a real
``virtual`` bus through :func:`controller.node.clock.run_loop`.

The car drives exactly along a straight path (with millimetre pose noise), so the engage tests
do not depend on how well the MPC tracks.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
import uuid
from dataclasses import dataclass, replace
from itertools import groupby, pairwise

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from node_script import (
    CYCLE_S,
    NO_FAULTS,
    POSE,
    CarState,
    Faults,
    ScriptedSender,
    car_on_path,
    flip_bit,
)

from controller.law.mpc import TubeMpc
from controller.law.path import ReferencePath
from controller.node.clock import run_loop
from controller.node.core import ControllerCore
from controller.node.cycle_record import CycleRecord
from controller.node.inputs import InputMonitor
from controller.node.modes import FaultReason, Mode, ModeInputs, ModeState, NodeConfig, next_mode
from controller.node.params import ControllerParams
from controller.node.status_frame import SOLVER_STATUS_CODE
from dbc.bus import open_bus
from dbc.codec import Decoded, Receiver, Sender, load_database

DB = load_database()
# The scripted car holds the engage request from its first frame; the latch that makes a node
# started that way wait for a new press has its own tests (test_a_node_started_with_...).
SETUP = ControllerParams(node=NodeConfig(engage_needs_release=False))
SPEED_MPS = 15.0
MAX_ANGLE_RAD = math.radians(25.0)
MAX_STEP_RAD = math.radians(15.0) * 0.02
QUANTUM_RAD = 2e-5
#: the core steps this long after the pose pair of its cycle arrived [s]
STEP_LATENCY_S = 0.002
#: first arc length of the car on the path [m]
S0_M = 20.0
_X = np.arange(0.0, 600.5, 0.5)
PATH = ReferencePath.from_points(_X, np.zeros_like(_X))
POSE_TIMEOUT_S = SETUP.node.stale_after_cycles * DB.spec("PosePosition").cycle_time_s
FAULT_TIME_S = SETUP.node.fault_time_s

M = Mode
TAKEOVERS = (FaultReason.DRIVER_TORQUE, FaultReason.DRIVER_BRAKE)
#: the transitions modes.py documents (ACTIVE -> OFF: the request dropped while an input was lost)
ALLOWED = {
    (M.OFF, M.STANDBY), (M.OFF, M.ACTIVE), (M.STANDBY, M.ACTIVE), (M.STANDBY, M.OFF),
    (M.ACTIVE, M.STANDBY), (M.ACTIVE, M.OFF), (M.ACTIVE, M.DEGRADED), (M.ACTIVE, M.FAULT),
    (M.DEGRADED, M.ACTIVE), (M.DEGRADED, M.FAULT), (M.DEGRADED, M.STANDBY), (M.DEGRADED, M.OFF),
    (M.FAULT, M.STANDBY), (M.FAULT, M.OFF),
    (M.OFF, M.SHADOW), (M.SHADOW, M.OFF),  # a shadow node's only modes
}


@pytest.fixture(scope="module")
def mpc() -> TubeMpc:
    """One MPC, its speed point built once (about a second); each core resets its plan."""
    m = TubeMpc(SETUP.vehicle, config=SETUP.mpc)
    m.prepare([SPEED_MPS])
    return m


def new_core(mpc: TubeMpc) -> ControllerCore:
    mpc.reset()
    return ControllerCore(PATH, SETUP, DB, mpc)


@dataclass(frozen=True)
class Cycle:
    """One control cycle as the bus saw it."""

    time_s: float
    record: CycleRecord
    command: dict[str, float]
    status: dict[str, float]
    measured_rad: float  # the SteerAngleMeas the core had when it stepped

    @property
    def mode(self) -> Mode:
        return self.record.mode

    @property
    def angle_rad(self) -> float:
        return self.command["SteerAngleCmd"]

    @property
    def enabled(self) -> bool:
        return bool(self.command["SteerEnable"])


def modes_in_order(cycles: list[Cycle]) -> list[Mode]:
    """The modes visited, consecutive repeats merged."""
    return [mode for mode, _ in groupby(c.mode for c in cycles)]


def assert_within_limits(angles: list[float]) -> None:
    a = np.asarray(angles, dtype=float)
    worst = int(np.argmax(np.abs(a)))
    assert abs(a[worst]) <= MAX_ANGLE_RAD, f"command {worst}: {math.degrees(a[worst])} deg"
    if a.size > 1:
        steps = np.abs(np.diff(a))
        worst = int(np.argmax(steps))
        assert steps[worst] <= MAX_STEP_RAD + 1e-12, (
            f"commands {worst} -> {worst + 1}: step of {math.degrees(steps[worst])} deg")


class Bench:
    """A core, a scripted car and the checks every cycle must pass (module docstring)."""

    def __init__(self, mpc: TubeMpc, seed: int = 1) -> None:
        self.core = new_core(mpc)
        self.car_tx = ScriptedSender(DB, position_noise_m=0.003, heading_noise_rad=0.0003,
                                     seed=seed)
        self.rx = Receiver(DB)
        self.seen = Receiver(DB)  # what the core accepted, by the same rules
        self.k = 0
        self.cycles: list[Cycle] = []
        self.engage_seen = False
        self.measured_rad = math.nan

    @property
    def t_s(self) -> float:
        return self.k * CYCLE_S

    def car(self, **state: object) -> CarState:
        speed = float(state.pop("speed_mps", SPEED_MPS))
        return car_on_path(PATH, S0_M + speed * self.t_s, speed, **state)

    def idle(self, duration_s: float) -> list[Cycle]:
        """Cycles with no frame at all, as the loop runs before the car's frames arrive."""
        return [self._advance([]) for _ in range(round(duration_s / CYCLE_S))]

    def run(self, duration_s: float, faults: Faults = NO_FAULTS, **state: object) -> list[Cycle]:
        """``duration_s`` of cycles with the car in ``state`` (see :class:`CarState`)."""
        out = []
        for _ in range(round(duration_s / CYCLE_S)):
            car = self.car(**state)
            out.append(self._advance(self.car_tx.cycle(self.t_s, car, faults)))
        return out

    def _advance(self, frames: list[can.Message]) -> Cycle:
        step_at = self.t_s + STEP_LATENCY_S
        for f in (f for f in frames if f.timestamp <= step_at):
            self._feed(f)
        cycle = self._step(step_at)
        for f in (f for f in frames if f.timestamp > step_at):
            self._feed(f)
        self.k += 1
        return cycle

    def _feed(self, frame: can.Message) -> None:
        seen = self.seen.check(frame)
        if isinstance(seen, Decoded) and seen.name == "DriverRequest":
            self.engage_seen = bool(seen.values["EngageRequest"])
        if isinstance(seen, Decoded) and seen.name == "SteeringStatus":
            self.measured_rad = seen.values["SteerAngleMeas"]
        self.core.on_frame(frame, frame.timestamp)

    def _step(self, now_s: float) -> Cycle:
        frames = self.core.cycle(now_s)
        record = self.core.last_record
        decoded = [self.rx.check(f) for f in frames]
        assert all(isinstance(d, Decoded) for d in decoded), decoded
        names = [d.name for d in decoded]
        # ControllerInfo with the first cycle's status and every 50th after
        info = ["ControllerInfo"] if self.k % 50 == 0 else []
        assert names == ["SteeringCommand", "ControllerStatus", *info], (self.k, names)
        command, status = decoded[0].values, decoded[1].values
        cycle = Cycle(now_s, record, command, status, self.measured_rad)
        previous = self.cycles[-1] if self.cycles else None
        assert abs(cycle.angle_rad) <= MAX_ANGLE_RAD, (now_s, cycle.angle_rad)
        if previous is not None:
            step = abs(cycle.angle_rad - previous.angle_rad)
            assert step <= MAX_STEP_RAD + 1e-12, (now_s, previous.angle_rad, cycle.angle_rad)
        assert cycle.enabled == record.enabled == (record.mode in (Mode.ACTIVE, Mode.DEGRADED))
        assert status["ControllerMode"] == int(record.mode)
        assert status["FaultReason"] == int(record.reason)
        if previous is not None and previous.mode != record.mode:
            change = (previous.mode, record.mode)
            assert change in ALLOWED, f"undocumented transition {change} at {now_s} s"
            if previous.mode is Mode.FAULT and record.reason not in TAKEOVERS:
                assert not self.engage_seen, f"left FAULT with the engage request on at {now_s}"
            if record.mode is Mode.ACTIVE and previous.mode in (Mode.OFF, Mode.STANDBY):
                assert self.engage_seen
        self.cycles.append(cycle)
        return cycle


@pytest.fixture
def bench(mpc: TubeMpc) -> Bench:
    return Bench(mpc)


# ---- engaging ------------------------------------------------------------------------------

@pytest.mark.parametrize(("faults", "state", "reason"), [
    (Faults(skip=POSE), {}, FaultReason.POSE_STALE),
    (Faults(skip=frozenset({"PoseHeading"})), {}, FaultReason.POSE_STALE),
    (Faults(skip=frozenset({"VehicleDynamics"})), {}, FaultReason.DYNAMICS_STALE),
    (Faults(skip=frozenset({"SteeringStatus"})), {}, FaultReason.STEERING_STALE),
    (Faults(skip=frozenset({"DriverRequest"})), {}, FaultReason.DRIVER_REQUEST_STALE),
    (NO_FAULTS, {"pose_status": 0}, FaultReason.POSE_INVALID),
    (NO_FAULTS, {"speed_mps": 0.0}, FaultReason.DYNAMICS_STALE),
], ids=["no-pose", "no-heading", "no-dynamics", "no-steering", "no-driver", "pose-invalid",
        "standing"])
def test_off_until_every_input_is_present_and_valid(bench, faults, state, reason):
    lacking = bench.run(0.5, faults, **state)
    assert {c.mode for c in lacking} == {Mode.OFF}
    assert {c.record.reason for c in lacking} == {reason}
    assert not any(c.enabled for c in lacking)
    # the engage request was on all along: completing the inputs engages
    complete = bench.run(0.2)
    assert complete[-1].mode is Mode.ACTIVE
    assert modes_in_order(bench.cycles) == [Mode.OFF, Mode.ACTIVE]


@pytest.mark.parametrize("actuator_state", [1, 2], ids=["ready", "active"])
def test_standby_without_the_request_active_with_it(bench, actuator_state):
    standby = bench.run(0.5, engage=False, actuator_state=actuator_state)
    assert {(c.mode, c.record.reason) for c in standby} == {(Mode.STANDBY, FaultReason.NONE)}
    assert not any(c.enabled for c in standby)
    # a Ready EPS goes Active on the commands it is given
    active = bench.run(0.04, actuator_state=actuator_state) + bench.run(0.46)
    assert {c.mode for c in active} == {Mode.ACTIVE}
    assert all(c.enabled and c.record.mpc is not None for c in active)
    dropped = bench.run(0.2, engage=False, actuator_state=actuator_state)
    assert dropped[-1].mode is Mode.STANDBY and not dropped[-1].enabled
    assert modes_in_order(bench.cycles) == [Mode.STANDBY, Mode.ACTIVE, Mode.STANDBY]


def test_an_eps_that_stays_ready_while_the_node_steers_is_a_fault(bench):
    """Engaged on a Ready EPS that never goes Active (it refuses every command: its own
    checks, a wheel it reads otherwise than it reports): the node does not sit ACTIVE while
    nothing steers. DEGRADED once the EPS has stayed Ready for eps_activation_timeout_s, FAULT
    (ACTUATOR_FAULT, latched) fault_time_s later."""
    timeout = SETUP.node.eps_activation_timeout_s
    bench.run(0.2, engage=False, actuator_state=1)
    cycles = bench.run(timeout + FAULT_TIME_S + 0.2, actuator_state=1)
    engaged = next(c for c in cycles if c.mode is Mode.ACTIVE).time_s
    degraded = next(c for c in cycles if c.mode is Mode.DEGRADED)
    assert degraded.record.reason is FaultReason.ACTUATOR_FAULT
    assert degraded.time_s - engaged == pytest.approx(timeout + CYCLE_S, abs=1e-9)
    assert all(c.mode is Mode.ACTIVE for c in cycles
               if engaged <= c.time_s < engaged + timeout - 1e-9)
    fault = next(c for c in cycles if c.mode is Mode.FAULT)
    assert fault.record.reason is FaultReason.ACTUATOR_FAULT
    assert fault.time_s - degraded.time_s == pytest.approx(FAULT_TIME_S, abs=CYCLE_S + 1e-9)
    assert not any(c.enabled for c in cycles if c.time_s >= fault.time_s)
    # latched: the EPS going Active now does not hand the wheel back
    assert {c.mode for c in bench.run(0.3)} == {Mode.FAULT}


def test_an_eps_ready_for_less_than_the_timeout_keeps_the_node_active(bench):
    """Engaged on a Ready EPS that goes Active 0.1 s later (a slow handshake), and one that
    drops to Ready for 0.1 s while driving: no fault."""
    timeout = SETUP.node.eps_activation_timeout_s
    bench.run(0.2, engage=False, actuator_state=1)
    cycles = bench.run(timeout / 2, actuator_state=1) + bench.run(0.3)
    cycles += bench.run(timeout / 2, actuator_state=1) + bench.run(0.3)
    assert Mode.ACTIVE in {c.mode for c in cycles}
    assert {c.mode for c in cycles} <= {Mode.STANDBY, Mode.ACTIVE}


def test_an_eps_that_drops_to_ready_while_driving_is_a_fault(bench):
    timeout = SETUP.node.eps_activation_timeout_s
    bench.run(0.3)
    cycles = bench.run(timeout + FAULT_TIME_S + 0.1, actuator_state=1)
    degraded = next(c for c in cycles if c.mode is Mode.DEGRADED)
    assert degraded.record.reason is FaultReason.ACTUATOR_FAULT
    assert degraded.time_s - cycles[0].time_s == pytest.approx(timeout, abs=CYCLE_S + 1e-9)
    assert cycles[-1].mode is Mode.FAULT


def test_engages_on_the_first_cycle_after_the_request_arrives(bench):
    bench.run(0.3, engage=False)
    cycles = bench.run(0.2)
    # the request is sent every 50 ms: the first frame with it comes at the next 50 ms mark
    first_request_s = math.ceil(0.3 / 0.05 - 1e-9) * 0.05
    first_active = next(c for c in cycles if c.mode is Mode.ACTIVE)
    assert first_active.time_s == pytest.approx(first_request_s + STEP_LATENCY_S)
    assert all(c.mode is Mode.STANDBY for c in cycles if c.time_s < first_active.time_s)


@pytest.mark.parametrize("actuator_state", [0, 3, 4, 5],
                         ids=["off", "hold-on-timeout", "return-to-centre", "fault"])
def test_does_not_engage_unless_the_actuator_is_ready(bench, actuator_state):
    """Only an actuator that reports Ready (1) or Active (2) can be given the wheel."""
    cycles = bench.run(0.5, actuator_state=actuator_state)
    assert not any(c.enabled for c in cycles), (
        f"enabled in cycles {[i for i, c in enumerate(cycles) if c.enabled]} with "
        f"ActuatorState {actuator_state}; modes {modes_in_order(cycles)}")


def test_actuator_fault_while_active_latches_fault(bench):
    bench.run(0.3)
    faulted = bench.run(0.1, actuator_state=5)
    assert faulted[0].mode is Mode.FAULT
    assert faulted[0].record.reason is FaultReason.ACTUATOR_FAULT
    assert not faulted[0].enabled
    healthy_again = bench.run(0.3)
    assert {c.mode for c in healthy_again} == {Mode.FAULT}
    bench.run(0.1, engage=False)
    bench.run(0.1)
    assert modes_in_order(bench.cycles) == [Mode.ACTIVE, Mode.FAULT, Mode.STANDBY, Mode.ACTIVE]


# ---- losing the pose -----------------------------------------------------------------------

@pytest.mark.parametrize(("faults", "reason", "rejection"), [
    (Faults(skip=POSE), FaultReason.POSE_STALE, None),
    (Faults(corrupt=POSE), FaultReason.E2E_ERROR, "bad_crc"),
    (Faults(freeze=POSE), FaultReason.E2E_ERROR, "counter_repeated"),
], ids=["stale", "crc-error", "frozen-counter"])
def test_lost_pose_degrades_then_faults_and_latches(bench, faults, reason, rejection):
    healthy = bench.run(0.5)
    assert {c.mode for c in healthy} == {Mode.ACTIVE}
    last_pose_s = healthy[-1].time_s - STEP_LATENCY_S
    lost = bench.run(0.5, faults)

    degraded = [c for c in lost if c.mode is Mode.DEGRADED]
    fault = [c for c in lost if c.mode is Mode.FAULT]
    assert degraded and fault
    assert POSE_TIMEOUT_S < degraded[0].time_s - last_pose_s <= POSE_TIMEOUT_S + CYCLE_S + 1e-9
    assert FAULT_TIME_S - 1e-9 <= fault[0].time_s - degraded[0].time_s <= (
        FAULT_TIME_S + CYCLE_S + 1e-9)
    assert all(c.enabled for c in degraded) and not any(c.enabled for c in fault)
    assert {c.record.reason for c in degraded + fault} == {reason}
    if rejection is None:  # silence is not an E2E error
        assert sum(bench.core.monitor.rejected.values()) == 0
    else:
        assert bench.core.monitor.rejected[rejection] >= 2 * len(lost) - 2

    # the pose is back, the request still on: FAULT stays
    back = bench.run(0.5)
    assert {c.mode for c in back} == {Mode.FAULT}
    # the request drops: STANDBY (the inputs are valid), then ACTIVE on a new request
    released = bench.run(0.2, engage=False)
    assert released[-1].mode is Mode.STANDBY
    bench.run(0.2)
    assert modes_in_order(bench.cycles) == [
        Mode.ACTIVE, Mode.DEGRADED, Mode.FAULT, Mode.STANDBY, Mode.ACTIVE]


def test_short_pose_dropout_recovers_without_fault(bench):
    bench.run(0.5)
    # lost for a little longer than the timeout, far less than the fault time
    bench.run(POSE_TIMEOUT_S + 2 * CYCLE_S, Faults(skip=POSE))
    after = bench.run(0.4)
    assert after[-1].mode is Mode.ACTIVE
    assert modes_in_order(bench.cycles) == [Mode.ACTIVE, Mode.DEGRADED, Mode.ACTIVE]


def test_an_estimate_gone_nan_degrades_with_its_own_reason_and_recovers(bench):
    """A numerical fault inside the filter (its state NaN, as a bit flip would leave it): the
    cycle says so (EstimateInvalid, not a lost pose or an off-path car), holds the plan as
    DEGRADED, and the filter starts again from the next pose."""
    bench.run(0.5)
    cycle = bench.core.cycle

    def flipped(now_s: float):
        # between the frames' fusion and the cycle's checks, as hil's non_finite fault does
        bench.core.estimator._kf.x[:] = math.nan
        bench.core.cycle = cycle
        return cycle(now_s)

    bench.core.cycle = flipped
    after = bench.run(0.4)
    degraded = [c for c in after if c.mode is Mode.DEGRADED]
    assert degraded and {c.record.reason for c in degraded} == {FaultReason.ESTIMATE_INVALID}
    assert degraded[0] is after[0] and all(c.enabled for c in degraded)
    assert after[-1].mode is Mode.ACTIVE
    assert modes_in_order(bench.cycles) == [Mode.ACTIVE, Mode.DEGRADED, Mode.ACTIVE]


def test_fault_released_while_the_pose_is_still_lost_goes_off(bench):
    bench.run(0.3)
    bench.run(0.5, Faults(skip=POSE))
    released = bench.run(0.2, Faults(skip=POSE), engage=False)
    assert released[-1].mode is Mode.OFF
    assert released[-1].record.reason is FaultReason.POSE_STALE
    bench.run(0.2, engage=False)
    bench.run(0.2)
    assert modes_in_order(bench.cycles) == [
        Mode.ACTIVE, Mode.DEGRADED, Mode.FAULT, Mode.OFF, Mode.STANDBY, Mode.ACTIVE]


# ---- the steering limits -------------------------------------------------------------------

def test_commands_within_limits_across_every_mode_change(bench):
    """Every mode and most transitions, with the wheel far from the command again and again
    (the phases in STANDBY are long enough for the command to reach the wheel at 15 deg/s)."""
    far = math.radians(20.0)
    bench.idle(0.1)                                              # OFF, nothing on the bus
    bench.run(1.6, engage=False, steer_angle_rad=far)            # STANDBY, wheel at 20 deg
    bench.run(0.4, steer_angle_rad=far)                          # ACTIVE
    bench.run(0.1, Faults(skip=POSE), steer_angle_rad=-far)      # DEGRADED
    bench.run(0.3, steer_angle_rad=-far)                         # ACTIVE again
    bench.run(0.4, Faults(corrupt=POSE), steer_angle_rad=far)    # DEGRADED, FAULT
    bench.run(0.2, Faults(corrupt=POSE), engage=False, steer_angle_rad=-far)  # OFF
    bench.run(3.6, engage=False, steer_angle_rad=0.5)            # STANDBY, wheel beyond 25 deg
    bench.run(0.3, steer_angle_rad=0.5)                          # STANDBY: no command reaches
    bench.run(0.2, engage=False, steer_angle_rad=-0.5)           # STANDBY
    assert {c.mode for c in bench.cycles} == set(Mode) - {Mode.SHADOW}  # a shadow node's own
    assert_within_limits([c.angle_rad for c in bench.cycles])
    assert max(c.angle_rad for c in bench.cycles) >= MAX_ANGLE_RAD - QUANTUM_RAD


def _engage_with_wheel_at_20_deg(bench: Bench, start: str) -> list[Cycle]:
    far = math.radians(20.0)
    if start == "node-running-first":
        bench.idle(0.2)
    elif start == "wheel-turned-in-standby":
        bench.run(1.0, engage=False)
    return bench.run(2.0, steer_angle_rad=far)


@pytest.mark.parametrize("start", ["inputs-at-start", "node-running-first",
                                   "wheel-turned-in-standby"])
def test_first_enabled_command_starts_from_the_measured_angle(bench, start):
    """Engaging never steps the wheel, whatever the command was before (the node may have been
    sending for a while): the first enabled command lies within two rate steps (0.6 deg) of
    where the wheel is, one for the disabled command trailing a wheel that moves, one for the
    first enabled step."""
    cycles = _engage_with_wheel_at_20_deg(bench, start)
    assert_within_limits([c.angle_rad for c in bench.cycles])
    enabled = [c for c in cycles if c.enabled]
    assert enabled, f"never engaged: {modes_in_order(cycles)}"
    first = enabled[0]
    assert abs(first.angle_rad - first.measured_rad) <= 2 * MAX_STEP_RAD + 1e-12, (
        f"first enabled command {math.degrees(first.angle_rad):.3f} deg with the wheel at "
        f"{math.degrees(first.measured_rad):.3f} deg")


def test_no_engaging_with_the_wheel_beyond_the_angle_limit(bench):
    """A wheel at 30 deg (inside the DBC's range) is beyond every command (25 deg at most):
    engaging there would step the wheel to the limit. The gate compares the command with the
    measured angle as it is, not as the limiter would clamp it; once the driver brings the
    wheel back within reach, the command catches up and the node engages without a step."""
    thirty = math.radians(30.0)
    waiting = bench.run(2.0, engage=False, steer_angle_rad=thirty)
    assert waiting[-1].angle_rad >= MAX_ANGLE_RAD - QUANTUM_RAD  # the command is at the limit
    requested = bench.run(0.5, steer_angle_rad=thirty)
    assert not any(c.enabled for c in requested), (
        f"engaged with the wheel at 30 deg and the command at "
        f"{math.degrees(next(c for c in requested if c.enabled).angle_rad):.3f} deg")
    assert {c.mode for c in requested} == {Mode.STANDBY}
    back = bench.run(1.0, steer_angle_rad=math.radians(20.0))
    enabled = [c for c in back if c.enabled]
    assert enabled and abs(enabled[0].angle_rad - enabled[0].measured_rad) <= (
        2 * MAX_STEP_RAD + 1e-12)
    assert_within_limits([c.angle_rad for c in bench.cycles])


def _measured_profile(t_s: float) -> float:
    """The wheel [rad] at ``t_s`` [s] into the test: straight, turned to 20 deg faster than
    15 deg/s, then beyond the 25 deg limit, then back across zero."""
    if t_s < 0.3:
        return 0.0
    if t_s < 1.9:
        return math.radians(20.0)
    if t_s < 3.1:
        return math.radians(30.0)
    return math.radians(-10.0)


def _assert_follows_measured(cycles: list[Cycle]) -> None:
    for prev, cur in pairwise(cycles):
        assert not cur.enabled
        target = min(max(cur.measured_rad, -MAX_ANGLE_RAD), MAX_ANGLE_RAD)
        gap = target - prev.angle_rad
        moved = cur.angle_rad - prev.angle_rad
        if abs(gap) <= MAX_STEP_RAD - QUANTUM_RAD:
            assert abs(cur.angle_rad - target) <= QUANTUM_RAD + 1e-12, (cur.time_s, target)
        else:  # rate limited: a full step toward the measured angle
            assert math.copysign(1.0, moved) == math.copysign(1.0, gap), (cur.time_s, gap)
            assert abs(moved) >= MAX_STEP_RAD - QUANTUM_RAD, (cur.time_s, moved)


@pytest.mark.parametrize("mode", [Mode.OFF, Mode.STANDBY, Mode.FAULT])
def test_not_steering_the_command_follows_the_measured_angle_through_the_limiter(bench, mode):
    if mode is Mode.FAULT:
        bench.run(0.2)
        bench.run(0.1, actuator_state=5)
    state = {Mode.OFF: {"pose_status": 0}, Mode.STANDBY: {"engage": False},
             Mode.FAULT: {}}[mode]
    start, t0 = len(bench.cycles), bench.t_s
    while bench.t_s - t0 < 3.6 - 1e-9:
        bench.run(CYCLE_S, steer_angle_rad=_measured_profile(bench.t_s - t0), **state)
    cycles = bench.cycles[start:]
    assert {c.mode for c in cycles} == {mode}
    _assert_follows_measured(cycles)
    twenty = math.radians(20.0)
    # it caught up with the wheel at 20 deg, sat at the limit while the wheel was beyond it,
    # and unwound at the full rate when the wheel came back
    assert any(c.angle_rad == pytest.approx(twenty, abs=QUANTUM_RAD) for c in cycles)
    assert cycles[int(3.0 / CYCLE_S)].angle_rad >= MAX_ANGLE_RAD - QUANTUM_RAD
    assert cycles[-1].angle_rad <= MAX_ANGLE_RAD - 0.4 / CYCLE_S * (MAX_STEP_RAD - QUANTUM_RAD)


# ---- the driver's takeover ------------------------------------------------------------------

def _released(cycles: list[Cycle], reason: FaultReason) -> Cycle:
    first = next(c for c in cycles if not c.enabled)
    assert first.mode is Mode.STANDBY and first.record.reason is reason
    assert first.status["FaultReason"] == int(reason)
    return first


def _assert_needs_a_new_edge(bench: Bench, reason: FaultReason) -> None:
    held = bench.run(0.6)  # hands off, pedal up, the request still on: stays released
    assert {(c.mode, c.record.reason) for c in held} == {(Mode.STANDBY, reason)}
    bench.run(0.1, engage=False)
    again = bench.run(0.2)
    assert again[-1].mode is Mode.ACTIVE
    assert modes_in_order(bench.cycles) == [Mode.ACTIVE, Mode.STANDBY, Mode.ACTIVE]


@pytest.mark.parametrize("held_at_start", [True, False])
def test_a_node_started_with_the_engage_request_on_waits_for_a_new_press(mpc,
                                                                        held_at_start):
    """A node (re)started while the driver holds the switch does not take the wheel by itself:
    STANDBY with EngageHeld, never enabled, until the request drops and comes back. One that
    first hears the request off engages on the press."""
    mpc.reset()
    bench = Bench(mpc)
    bench.core = ControllerCore(PATH, replace(SETUP, node=replace(
        SETUP.node, engage_needs_release=True)), DB, mpc)
    if held_at_start:
        held = bench.run(0.6)
        assert not any(c.enabled for c in held)
        assert (held[-1].mode, held[-1].record.reason) == (Mode.STANDBY, FaultReason.ENGAGE_HELD)
    bench.run(0.1, engage=False)
    again = bench.run(0.3)
    assert again[-1].mode is Mode.ACTIVE and again[-1].enabled
    assert modes_in_order(bench.cycles)[-1] is Mode.ACTIVE


def test_the_driver_s_torque_held_releases_without_a_step_and_needs_a_new_edge(bench):
    """The hands turn the wheel (measured 2 deg away from the plan) with 2 N m: the node lets go
    once the torque has been seen for the hold time, the command then follows the measured angle
    through the limiter, and it engages again only after the request drops and comes back."""
    bench.run(0.5)
    turned = math.radians(2.0)
    start = bench.t_s
    cycles = bench.run(0.5, steer_torque_nm=2.0, steer_angle_rad=turned)
    first = _released(cycles, FaultReason.DRIVER_TORQUE)
    # the torque is on the DriverRequest every 50 ms: first seen at the next 50 ms mark
    seen = math.ceil(start / 0.05 - 1e-9) * 0.05
    hold = SETUP.node.driver_torque_time_s
    assert hold <= first.time_s - seen <= hold + CYCLE_S + STEP_LATENCY_S + 1e-9
    _assert_follows_measured([c for c in cycles if c.time_s >= first.time_s])
    assert_within_limits([c.angle_rad for c in bench.cycles])
    _assert_needs_a_new_edge(bench, FaultReason.DRIVER_TORQUE)


def test_a_torque_below_the_threshold_keeps_the_controller_steering(bench):
    bench.run(0.5)
    cycles = bench.run(1.0, steer_torque_nm=SETUP.node.driver_torque_threshold_nm - 0.01)
    assert all(c.enabled and c.mode is Mode.ACTIVE for c in cycles)


def test_the_brake_releases_on_the_first_cycle_that_sees_it(bench):
    bench.run(0.5)
    start = bench.t_s
    cycles = bench.run(0.3, brake=True)
    first = _released(cycles, FaultReason.DRIVER_BRAKE)
    seen = math.ceil(start / 0.05 - 1e-9) * 0.05
    assert first.time_s == pytest.approx(seen + STEP_LATENCY_S)
    _assert_needs_a_new_edge(bench, FaultReason.DRIVER_BRAKE)


def test_the_eps_giving_the_wheel_to_the_driver_releases_at_once(bench):
    """SteeringStatus says DriverOverride (the EPS's own threshold, a hard pull): the node
    releases on the next cycle, before its own torque timer would."""
    bench.run(0.5)
    cycles = bench.run(0.2, actuator_state=1, actuator_fault=5, steer_torque_nm=4.0)
    assert not cycles[0].enabled
    _released(cycles, FaultReason.DRIVER_TORQUE)


def test_a_latched_override_code_with_the_eps_following_is_not_a_takeover(bench):
    """ActuatorFault is the EPS's latest reason, latched: DriverOverride from an earlier
    takeover, with the EPS Active again, must not release the wheel on every engagement."""
    bench.run(0.5)
    cycles = bench.run(0.5, actuator_state=2, actuator_fault=5)
    assert all(c.enabled and c.mode is Mode.ACTIVE for c in cycles)


def test_a_takeover_ends_a_latched_fault(bench):
    bench.run(0.3)
    bench.run(0.1, actuator_state=5)
    assert bench.cycles[-1].mode is Mode.FAULT
    cycles = bench.run(0.2, actuator_state=5, brake=True)
    assert cycles[-1].mode is Mode.STANDBY
    assert cycles[-1].record.reason is FaultReason.DRIVER_BRAKE


# ---- a pose that jumps --------------------------------------------------------------------

def test_a_pose_that_jumps_while_steering_is_refused_and_the_node_faults(bench):
    """2 m sideways from one pose to the next (a localisation jump, or a replayed old pose):
    refused while steering, so the pose goes stale, DEGRADED, FAULT; the commands stay within
    the limits throughout."""
    bench.run(0.5)
    jumped = bench.run(0.5, lateral_offset_m=2.0)
    assert bench.core.counts["pose_jumps"] > 0
    assert [m for m in modes_in_order(jumped)] == [Mode.ACTIVE, Mode.DEGRADED, Mode.FAULT]
    assert jumped[-1].record.reason is FaultReason.POSE_STALE


def test_a_pose_within_the_jump_bound_is_taken(bench):
    bench.run(0.5)
    moved = bench.run(0.5, lateral_offset_m=SETUP.node.max_pose_jump_m * 0.8)
    assert {c.mode for c in moved} == {Mode.ACTIVE}
    assert bench.core.counts["pose_jumps"] == 0


def test_not_steering_a_jumped_pose_is_the_new_start(bench):
    bench.run(0.5, engage=False)
    moved = bench.run(0.5, engage=False, lateral_offset_m=2.0)
    assert {c.mode for c in moved} == {Mode.STANDBY}
    assert bench.core.counts["pose_jumps"] == 0


# ---- shadow mode ----------------------------------------------------------------------------

@pytest.fixture
def shadow_bench(mpc: TubeMpc) -> Bench:
    bench = Bench(mpc)
    mpc.reset()
    setup = dataclasses.replace(SETUP, node=dataclasses.replace(SETUP.node, shadow=True))
    bench.core = ControllerCore(PATH, setup, DB, mpc)
    return bench


def test_a_shadow_node_solves_every_cycle_and_never_steers(shadow_bench):
    """With or without the engage request the node runs its law in SHADOW (the MPC solved, the
    request recorded) while every command goes out not enabled, following the driver's wheel
    through the limiter; the status frame says Shadow (5)."""
    bench = shadow_bench
    start = len(bench.cycles)
    t0 = bench.t_s
    while bench.t_s - t0 < 3.6 - 1e-9:
        bench.run(CYCLE_S, engage=bench.k % 50 < 25,
                  steer_angle_rad=_measured_profile(bench.t_s - t0),
                  lateral_offset_m=0.3)
    cycles = bench.cycles[start:]
    assert {c.mode for c in cycles} == {Mode.SHADOW}
    assert all(c.status["ControllerMode"] == 5 for c in cycles)
    assert all(c.record.mpc is not None and math.isfinite(c.record.requested_rad)
               for c in cycles)
    # the car is 0.3 m left of the path: the law would steer it back
    assert max(abs(c.record.requested_rad - c.measured_rad) for c in cycles) > 1e-3
    _assert_follows_measured(cycles)
    assert all(c.record.measured_rad == c.measured_rad for c in cycles[1:])


def test_a_shadow_node_is_off_while_an_input_is_lost_and_shadows_again_after(shadow_bench):
    bench = shadow_bench
    bench.run(0.4)
    lost = bench.run(0.4, Faults(skip=POSE))
    assert lost[-1].mode is Mode.OFF and lost[-1].record.reason is FaultReason.POSE_STALE
    back = bench.run(0.2)
    assert back[-1].mode is Mode.SHADOW
    assert modes_in_order(bench.cycles) == [Mode.SHADOW, Mode.OFF, Mode.SHADOW]
    assert not any(c.enabled for c in bench.cycles)


def test_a_shadow_node_keeps_watching_through_solver_fallbacks(shadow_bench, monkeypatch):
    """Every QP falling back: a steering node would count it as a lost input; a shadow node
    steers nothing, so it stays in SHADOW and its records and status say fallback."""
    bench = shadow_bench
    decide = bench.core.law.decide

    def failing(inputs):
        decision = decide(inputs)
        return decision._replace(result=decision.result._replace(fallback=True))

    monkeypatch.setattr(bench.core.law, "decide", failing)
    cycles = bench.run(1.0)
    assert {c.mode for c in cycles} == {Mode.SHADOW}
    assert all(c.record.mpc.fallback for c in cycles)
    assert all(c.status["SolverStatus"] == 5 for c in cycles)  # the DBC's "Fallback"


@pytest.mark.parametrize("engage", [True, False])
def test_the_mode_machine_of_a_shadow_node(engage: bool):
    for state in (ModeState(), ModeState(Mode.SHADOW)):
        assert next_mode(state, ModeInputs(0.0, FaultReason.NONE, engage, False, True,
                                           shadow=True), 0.2) == ModeState(Mode.SHADOW)
        assert next_mode(state, ModeInputs(0.0, FaultReason.DYNAMICS_STALE, engage, False, True,
                                           shadow=True), 0.2) == \
            ModeState(Mode.OFF, FaultReason.DYNAMICS_STALE)


# ---- the status frame ----------------------------------------------------------------------

def test_status_frame_reports_the_cycle_record(bench):
    bench.idle(0.1)
    bench.run(0.3, engage=False)
    bench.run(0.3)
    bench.run(0.4, Faults(skip=POSE))
    bench.run(0.2, Faults(skip=POSE), engage=False)
    bench.run(0.2, engage=False, pose_status=0)
    seen = {(c.mode, c.record.reason) for c in bench.cycles}
    assert {(Mode.OFF, FaultReason.POSE_STALE), (Mode.STANDBY, FaultReason.NONE),
            (Mode.ACTIVE, FaultReason.NONE), (Mode.DEGRADED, FaultReason.POSE_STALE),
            (Mode.FAULT, FaultReason.POSE_STALE), (Mode.OFF, FaultReason.POSE_INVALID)} <= seen
    for c in bench.cycles:
        assert c.status["ControllerMode"] == int(c.mode)
        assert c.status["FaultReason"] == int(c.record.reason)
        mpc = c.record.mpc
        if mpc is None:
            assert c.status["SolverStatus"] == 0 and c.status["SolveTime"] == 0.0
        else:
            expected = 5 if mpc.fallback else SOLVER_STATUS_CODE[mpc.status]
            assert c.status["SolverStatus"] == expected
        if math.isfinite(c.record.estimate[0]):
            assert c.status["LateralErrorEst"] == pytest.approx(c.record.estimate[0], abs=6e-4)
    assert any(c.status["SolverStatus"] == 1 for c in bench.cycles if c.mode is Mode.ACTIVE)


def test_an_error_inside_the_cycle_latches_fault_and_still_reports_it(bench, monkeypatch):
    """The exception barrier: a bug in the solver path must not kill the node or step the wheel;
    the command goes out not enabled, the status says INTERNAL_ERROR, and FAULT holds until the
    engage request drops."""
    healthy = bench.run(0.3)
    assert healthy[-1].mode is Mode.ACTIVE

    def broken(*args, **kwargs):
        raise RuntimeError("a bug in the solver path")

    monkeypatch.setattr(bench.core.law.mpc, "solve", broken)
    broken_cycles = bench.run(0.2)  # every cycle checked: frames valid, limits kept
    assert {(c.mode, c.record.reason) for c in broken_cycles} == {
        (Mode.FAULT, FaultReason.INTERNAL_ERROR)}
    assert not any(c.enabled for c in broken_cycles)
    assert bench.core.counts["internal_errors"] == 1  # latched: no solve tried again
    monkeypatch.undo()
    assert {c.mode for c in bench.run(0.2)} == {Mode.FAULT}
    bench.run(0.1, engage=False)
    assert bench.run(0.2)[-1].mode is Mode.ACTIVE


def test_finish_without_a_step_sends_nothing_and_a_failing_finish_still_records(bench,
                                                                             monkeypatch):
    assert bench.core.finish(0.0) == []
    bench.run(0.3)
    before = bench.core.counts["internal_errors"]

    def broken(*args, **kwargs):
        raise RuntimeError("a bug in the status frame")

    monkeypatch.setattr(bench.core, "_status_frame", broken)
    now = bench.t_s + STEP_LATENCY_S
    frames = bench.core.step(now)
    assert [DB.spec_by_id(f.arbitration_id).name for f in frames] == ["SteeringCommand"]
    assert bench.core.finish(now) == []
    record = bench.core.last_record
    assert record.time_s == now  # this cycle's record, not the last one again
    assert bench.core.counts["internal_errors"] == before + 1
    assert bench.core.mode.reason is FaultReason.INTERNAL_ERROR


def test_a_non_finite_number_in_the_record_is_null_in_its_json_not_zero(bench):
    """JSON has no NaN: as_dict gives None for a NaN or infinity, in a list or alone, and the
    internals schema takes it."""
    from hil.harness import INTERNALS_SCHEMA
    from hil.json_schema import conform

    bench.run(0.3)
    record = dataclasses.replace(bench.core.last_record,
                                 estimate=np.array([0.1, math.nan, 0.0, math.inf]),
                                 feedback_rad=math.nan)
    row = record.as_dict()
    assert row["estimate"] == [0.1, None, 0.0, None]
    assert row["feedback_rad"] is None
    assert json.loads(json.dumps(row, allow_nan=False)) == row
    assert conform(INTERNALS_SCHEMA, row) == row


def test_mode_and_reason_values_are_the_dbc_value_tables():
    message = DB.cantools.get_message_by_name("ControllerStatus")
    for signal, enum_type in (("ControllerMode", Mode), ("FaultReason", FaultReason)):
        choices = message.get_signal_by_name(signal).choices
        assert {int(k): str(v).lower() for k, v in choices.items()} == {
            int(e): e.name.replace("_", "").lower() for e in enum_type}


def test_only_active_and_degraded_send_an_enabled_command():
    assert [m for m in Mode if m.steering] == [Mode.ACTIVE, Mode.DEGRADED]


# ---- anything the bus may carry ------------------------------------------------------------

KNOWN_IDS = sorted(m.frame_id for m in DB.messages)
CAR_MESSAGES = ["VehicleDynamics", "SteeringStatus", "PosePosition", "PoseHeading",
                "DriverRequest"]


def _signal_values(name: str) -> st.SearchStrategy[dict[str, float]]:
    """In-range values of every payload signal of ``name`` (the speed on the prepared point or
    standing, so no test builds another MPC speed point)."""
    fields: dict[str, st.SearchStrategy[float]] = {}
    for s in DB.spec(name).payload_signals:
        if s.name == "VehicleSpeed":
            fields[s.name] = st.sampled_from([0.0, SPEED_MPS, SPEED_MPS + 0.1])
        elif s.scale == 1.0:
            fields[s.name] = st.integers(int(s.minimum), int(s.maximum)).map(float)
        else:
            fields[s.name] = st.floats(s.minimum, s.maximum)
    return st.fixed_dictionaries(fields)


ACTIONS = st.one_of(
    st.tuples(st.just("ticks"), st.integers(1, 25),
              st.one_of(st.just(frozenset()), st.frozensets(st.sampled_from(CAR_MESSAGES))),
              st.one_of(st.just(frozenset()), st.frozensets(st.sampled_from(CAR_MESSAGES)))),
    st.tuples(st.just("flip"), st.lists(st.integers(0, 63), min_size=1, max_size=3)),
    st.tuples(st.just("truncate"), st.integers(0, 7)),
    st.tuples(st.just("unknown_id"), st.integers(0, 0x7FF).filter(lambda i: i not in KNOWN_IDS),
              st.binary(max_size=8)),
    st.tuples(st.just("extended_id"), st.one_of(st.sampled_from(KNOWN_IDS),
                                                st.integers(0, 0x1FFFFFFF)),
              st.binary(max_size=8)),
    st.tuples(st.just("remote"), st.sampled_from(KNOWN_IDS), st.integers(0, 8)),
    st.tuples(st.just("error_frame")),
    st.tuples(st.just("fd"), st.sampled_from(KNOWN_IDS), st.binary(min_size=8, max_size=64)),
    st.tuples(st.just("noise"), st.sampled_from(KNOWN_IDS), st.binary(min_size=8, max_size=8)),
    st.sampled_from(CAR_MESSAGES).flatmap(
        lambda name: st.tuples(st.just("values"), st.just(name), _signal_values(name))),
    st.tuples(st.just("car"), st.fixed_dictionaries({}, optional={
        "engage": st.booleans(),
        "steer_angle_rad": st.floats(-0.6, 0.6),
        "actuator_state": st.integers(0, 5),
        "pose_status": st.integers(0, 2),
        "lateral_offset_m": st.floats(-4.0, 4.0),
    })),
    st.tuples(st.just("step")),
    st.tuples(st.just("wait"), st.integers(1, 30)),
    st.tuples(st.just("rewind"), st.integers(1, 100)),
)


class _Fuzz:
    """A core fed any sequence of actions; every step's frames are checked."""

    def __init__(self, mpc: TubeMpc) -> None:
        self.core = new_core(mpc)
        self.car_tx = ScriptedSender(DB)
        self.other_tx = Sender(DB)  # a second sender of the car's ids: counters clash
        self.rx = Receiver(DB)
        self.t_ms = 0
        self.angles: list[float] = []
        self.modes: set[Mode] = set()
        self.car_state: dict[str, object] = {}

    @property
    def now_s(self) -> float:
        return self.t_ms / 1000.0 + STEP_LATENCY_S

    def scripted(self, faults: Faults = NO_FAULTS) -> list[can.Message]:
        s = S0_M + (SPEED_MPS * self.t_ms / 1000.0) % (PATH.length_m - 2 * S0_M)
        car = car_on_path(PATH, s, SPEED_MPS, **self.car_state)
        frames = self.car_tx.tick(self.t_ms, car, faults)
        self.t_ms += 10
        return frames

    def feed(self, frame: can.Message) -> None:
        self.core.on_frame(frame, self.now_s)
        if self.core.ready():
            self.step()

    def step(self) -> None:
        frames = self.core.cycle(self.now_s)
        decoded = [self.rx.check(f) for f in frames]
        assert all(isinstance(d, Decoded) for d in decoded), decoded
        command = decoded[0].values
        assert decoded[0].name == "SteeringCommand"
        assert bool(command["SteerEnable"]) == self.core.last_record.mode.steering
        self.angles.append(command["SteerAngleCmd"])
        self.modes.add(self.core.last_record.mode)
        assert_within_limits(self.angles[-2:])
        assert abs(self.angles[-1]) <= MAX_ANGLE_RAD

    def act(self, action: tuple) -> None:
        kind = action[0]
        ts = self.now_s
        if kind == "ticks":
            for _ in range(action[1]):
                for f in self.scripted(Faults(skip=action[2], corrupt=action[3])):
                    self.feed(f)
        elif kind in ("flip", "truncate"):
            frames = self.scripted()
            victim = frames[self.t_ms // 10 % len(frames)]
            for f in frames:
                if f is victim and kind == "flip":
                    for bit in action[1]:
                        f = flip_bit(f, bit)
                elif f is victim:
                    f = can.Message(arbitration_id=f.arbitration_id, is_extended_id=False,
                                    data=f.data[:action[1]], dlc=action[1], timestamp=ts)
                self.feed(f)
        elif kind in ("unknown_id", "extended_id", "noise"):
            self.feed(can.Message(arbitration_id=action[1], is_extended_id=kind == "extended_id",
                                  data=action[2], dlc=len(action[2]), timestamp=ts))
        elif kind == "remote":
            self.feed(can.Message(arbitration_id=action[1], is_extended_id=False,
                                  is_remote_frame=True, dlc=action[2], timestamp=ts))
        elif kind == "error_frame":
            self.feed(can.Message(is_error_frame=True, timestamp=ts))
        elif kind == "fd":
            self.feed(can.Message(arbitration_id=action[1], is_extended_id=False, is_fd=True,
                                  data=action[2], timestamp=ts))
        elif kind == "values":
            self.feed(self.other_tx.pack(action[1], action[2], timestamp=ts))
        elif kind == "car":
            self.car_state.update(action[1])
        elif kind == "step":
            self.step()
        elif kind == "wait":  # silence; the loop still steps at its deadlines
            for _ in range(action[1]):
                self.t_ms += 10
                if self.t_ms % 20 == 0:
                    self.step()
        elif kind == "rewind":  # the clock steps back by up to a second
            self.t_ms = max(0, self.t_ms - 10 * action[1])


@settings(max_examples=40, deadline=None)
@given(actions=st.lists(ACTIONS, min_size=10, max_size=80))
def test_any_frame_sequence_never_raises_nor_breaks_the_limits(mpc, actions):
    fuzz = _Fuzz(mpc)
    # engaged first, so that the sequence can break an ACTIVE node
    fuzz.act(("ticks", 30, frozenset(), frozenset()))
    assert fuzz.core.last_record.mode is Mode.ACTIVE
    for action in actions:
        fuzz.act(action)
    fuzz.step()
    assert_within_limits(fuzz.angles)


# ---- on a real bus -------------------------------------------------------------------------

@pytest.mark.bus
@pytest.mark.timeout(30)
def test_node_on_a_virtual_bus_engages_faults_and_releases(mpc):
    """run_loop in a thread on a virtual bus; this thread plays the car in real time: 1 s
    engaged, 0.8 s without a pose, 0.6 s with the request dropped.

    The inputs are fresh for 10 of their cycles here, not 3: this test is about the shell
    (frames in, a step per cycle, frames out), and a test thread that a busy machine delays by
    30 ms must not read as a lost input. The thresholds are the deterministic tests' business.
    """
    setup = ControllerParams(node=NodeConfig(stale_after_cycles=10.0, engage_needs_release=False))
    spec = f"virtual:test-node-{uuid.uuid4().hex}"
    mpc.reset()
    core = ControllerCore(PATH, setup, DB, mpc)
    stop = threading.Event()
    stats = {}
    node_bus, car_bus = open_bus(spec), open_bus(spec)
    loop = threading.Thread(
        target=lambda: stats.update(loop=run_loop(node_bus, core, stop=stop)), daemon=True)
    car_tx, rx = ScriptedSender(DB), Receiver(DB)
    received: list[Decoded] = []
    wheel_rad = 0.0

    def drain(timeout_s: float) -> None:
        nonlocal wheel_rad
        while (msg := car_bus.recv(timeout=timeout_s)) is not None:
            decoded = rx.check(msg)
            assert isinstance(decoded, Decoded), decoded
            received.append(decoded)
            if decoded.name == "SteeringCommand":
                wheel_rad = decoded.values["SteerAngleCmd"]  # an ideal actuator

    loop.start()
    try:
        t0 = time.monotonic()
        tick = 0
        while True:
            # a late thread skips the ticks it missed, so the phases last their real time
            tick = max(tick, int((time.monotonic() - t0) / 0.01))
            if tick >= 240:
                break
            faults = Faults(skip=POSE) if 100 <= tick < 180 else NO_FAULTS
            car = car_on_path(PATH, S0_M + SPEED_MPS * tick * 0.01, SPEED_MPS,
                              steer_angle_rad=wheel_rad, engage=tick < 180)
            for frame in car_tx.tick(tick * 10, car, faults):
                car_bus.send(frame)
            drain(0.0)
            tick += 1
            time.sleep(max(0.0, t0 + tick * 0.01 - time.monotonic()))
    finally:
        stop.set()
        loop.join(timeout=5.0)
        node_bus.shutdown()
    try:
        drain(0.05)
    finally:
        car_bus.shutdown()
    assert not loop.is_alive()

    commands = [d.values for d in received if d.name == "SteeringCommand"]
    statuses = [d.values for d in received if d.name == "ControllerStatus"]
    assert len(commands) == len(statuses) == stats["loop"].cycles > 0
    assert stats["loop"].send_errors == 0
    assert_within_limits([c["SteerAngleCmd"] for c in commands])
    modes = [Mode(int(s["ControllerMode"])) for s in statuses]
    enabled = [bool(c["SteerEnable"]) for c in commands]
    assert enabled == [m.steering for m in modes]
    first_active = modes.index(Mode.ACTIVE)
    first_fault = modes.index(Mode.FAULT)
    assert first_active < first_fault
    assert Mode(int(statuses[first_fault - 1]["ControllerMode"])) is Mode.DEGRADED
    assert FaultReason(int(statuses[first_fault]["FaultReason"])) is FaultReason.POSE_STALE
    assert modes[-1] is Mode.STANDBY


def _cycle_stepping_at(bench: Bench, delay_s: float) -> tuple[Cycle, float]:
    """One cycle of the bench whose step comes ``delay_s`` after the pose pair, and the
    filter's time just after the step."""
    frames = bench.car_tx.cycle(bench.t_s, bench.car())
    step_at = bench.t_s + delay_s
    for f in (f for f in frames if f.timestamp <= step_at):
        bench._feed(f)
    cycle = bench._step(step_at)
    filter_time = bench.core.estimator.time_s
    for f in (f for f in frames if f.timestamp > step_at):
        bench._feed(f)
    bench.k += 1
    return cycle, filter_time


def test_a_pose_fused_just_before_the_cycle_is_taken_as_it_is(bench):
    """The pose is fused at its position frame's time; a cycle within estimate_max_age_s of
    it uses that estimate, a later one predicts to its own time (NodeConfig)."""
    assert bench.run(0.5)[-1].mode is Mode.ACTIVE
    pose_time = bench.t_s
    fresh, filter_time = _cycle_stepping_at(bench, 0.0005)
    assert fresh.mode is Mode.ACTIVE
    assert filter_time == pytest.approx(pose_time, abs=1e-9)
    older, filter_time = _cycle_stepping_at(bench, 0.003)
    assert older.mode is Mode.ACTIVE
    assert filter_time == pytest.approx(older.time_s, abs=1e-9)


@pytest.mark.parametrize("age", [-0.001, 0.02, math.nan, True])
def test_estimate_max_age_is_validated(age):
    with pytest.raises(ValueError, match="estimate_max_age_s"):
        NodeConfig(estimate_max_age_s=age)


def test_a_yaw_rate_between_the_two_halves_of_a_pose_does_not_lose_the_pose(bench):
    """On a real bus VehicleDynamics (0x100) can win arbitration between PosePosition and
    PoseHeading; the yaw rate is fused at its own, later time, and the pose after it, not
    refused as a measurement older than one already fused."""
    assert bench.run(0.5)[-1].mode is Mode.ACTIVE
    for _ in range(10):
        frames = bench.car_tx.cycle(bench.t_s, bench.car())
        names = [DB.spec_by_id(f.arbitration_id).name for f in frames]
        position = names.index("PosePosition")
        heading = names.index("PoseHeading")
        late_dynamics = max(i for i, n in enumerate(names) if n == "VehicleDynamics")
        t0 = frames[position].timestamp
        frames[late_dynamics].timestamp = t0 + 0.0003  # won the bus after the position
        frames[heading].timestamp = t0 + 0.0006
        rest = [f for i, f in enumerate(frames) if i not in (position, late_dynamics, heading)]
        # arrivals in time order (a clock that steps back is a fault): the rest of the pose's
        # tick, then the position, the late yaw rate and the heading, then the next tick
        order = ([f for f in rest if f.timestamp <= t0]
                 + [frames[position], frames[late_dynamics], frames[heading]]
                 + [f for f in rest if f.timestamp > t0])
        before = bench.core.estimator.snapshot()
        for f in order[:order.index(frames[heading]) + 1]:
            bench._feed(f)
        after = bench.core.estimator.snapshot()
        assert after.pose.accepted == before.pose.accepted + 1
        assert after.pose.too_old == before.pose.too_old
        assert after.yaw_rate.accepted == before.yaw_rate.accepted + 2
        cycle = bench._step(t0 + STEP_LATENCY_S)
        assert cycle.mode is Mode.ACTIVE
        for f in order[order.index(frames[heading]) + 1:]:
            bench._feed(f)
        bench.k += 1


# ---- a clock that steps back ---------------------------------------------------------------

#: how far the tests' clock steps back [s]: far beyond the fault time and every input's timeout
CLOCK_STEP_BACK_S = 1.0


def _step_clock_back(bench: Bench, seconds: float = CLOCK_STEP_BACK_S) -> None:
    """The bench's clock (the car's frames and the core's cycles) goes back ``seconds``."""
    bench.k -= round(seconds / CYCLE_S)
    assert bench.k >= 0


def test_a_clock_stepped_back_while_degraded_faults_at_once(bench):
    """``now - last`` of a clock stepped back is negative: without a check DEGRADED outlasts its
    fault time by the step (here 1 s instead of 0.2 s)."""
    assert bench.run(1.5)[-1].mode is Mode.ACTIVE
    lost = bench.run(0.1, Faults(skip=POSE))
    assert lost[-1].mode is Mode.DEGRADED
    _step_clock_back(bench)
    after = bench.run(0.6, Faults(skip=POSE))
    assert (after[0].mode, after[0].record.reason) == (Mode.FAULT, FaultReason.CLOCK_BACKWARDS)
    assert not any(c.enabled for c in after)
    assert {c.mode for c in after} == {Mode.FAULT}
    assert bench.core.counts["clock_backwards"] == 1


def test_a_clock_stepped_back_as_every_input_is_lost_faults_at_once(bench):
    """Stepped back the moment the car goes silent, the inputs' times lie in the future: without
    a check they read as fresh and the node stays ACTIVE for the whole step."""
    assert bench.run(1.5)[-1].mode is Mode.ACTIVE
    _step_clock_back(bench)
    silent = bench.idle(0.5)
    assert (silent[0].mode, silent[0].record.reason) == (Mode.FAULT, FaultReason.CLOCK_BACKWARDS)
    assert not any(c.enabled for c in silent)
    assert_within_limits([c.angle_rad for c in bench.cycles])


def test_a_frame_stamped_before_the_last_cycle_faults_the_next_one(bench):
    """The core's time runs through its frames as well as its cycles: a frame earlier than the
    last time taken is the clock stepping back too."""
    assert bench.run(1.5)[-1].mode is Mode.ACTIVE
    back = bench.t_s - CLOCK_STEP_BACK_S
    frame = bench.car_tx.cycle(back, bench.car())[0]
    bench.core.on_frame(frame, back)
    cycle = bench._step(bench.t_s + STEP_LATENCY_S)
    assert (cycle.mode, cycle.record.reason) == (Mode.FAULT, FaultReason.CLOCK_BACKWARDS)


def test_after_a_clock_fault_the_node_works_on_the_new_time_line(bench):
    """The times taken before the step are forgotten: the inputs count as fresh again only once
    they arrive on the new time line, and after the request drops the node engages again."""
    bench.run(1.5)
    _step_clock_back(bench)
    assert {c.mode for c in bench.run(0.3)} == {Mode.FAULT}
    assert bench.run(0.2, engage=False)[-1].mode is Mode.STANDBY
    again = bench.run(0.4)
    assert again[-1].mode is Mode.ACTIVE and again[-1].record.mpc is not None
    assert modes_in_order(bench.cycles) == [Mode.ACTIVE, Mode.FAULT, Mode.STANDBY, Mode.ACTIVE]
    assert_within_limits([c.angle_rad for c in bench.cycles])


@pytest.mark.parametrize("when", [math.nan, math.inf, -math.inf])
def test_a_time_that_is_not_a_number_is_a_clock_fault(bench, when):
    assert bench.run(1.5)[-1].mode is Mode.ACTIVE
    frames = bench.core.step(when) + bench.core.finish(when)
    command = bench.rx.check(frames[0])
    assert isinstance(command, Decoded) and not command.values["SteerEnable"]
    assert abs(command.values["SteerAngleCmd"] - bench.cycles[-1].angle_rad) <= MAX_STEP_RAD
    assert bench.core.mode == (Mode.FAULT, FaultReason.CLOCK_BACKWARDS, None)
    frame = bench.car_tx.cycle(bench.t_s, bench.car())[0]
    bench.core.on_frame(frame, when)  # refused, never raises
    assert bench.core.counts["frame_errors"] == 0


def test_the_mode_machine_faults_on_a_time_before_degraded_began():
    """next_mode's own timer: ``now - since`` of a clock stepped back is negative, never the
    fault time, and would hold DEGRADED (and the plan) until the clock caught up."""
    degraded = ModeState(Mode.DEGRADED, FaultReason.POSE_STALE, degraded_since_s=10.0)
    lost = ModeInputs(10.1, FaultReason.POSE_STALE, engage_requested=True, actuator_fault=False)
    assert next_mode(degraded, lost, FAULT_TIME_S).mode is Mode.DEGRADED
    stepped_back = lost._replace(now_s=5.0)
    assert next_mode(degraded, stepped_back, FAULT_TIME_S) == (
        Mode.FAULT, FaultReason.CLOCK_BACKWARDS, None)
    active = next_mode(ModeState(Mode.ACTIVE), lost._replace(problem=FaultReason.CLOCK_BACKWARDS),
                       FAULT_TIME_S)
    assert active == (Mode.FAULT, FaultReason.CLOCK_BACKWARDS, None)


def test_an_input_stamped_after_now_is_not_fresh():
    monitor = InputMonitor(DB)
    spec = DB.spec("SteeringStatus")
    for name in ("PosePosition", "PoseHeading", "VehicleDynamics", "SteeringStatus",
                 "DriverRequest"):
        monitor.last_accepted_s[name] = 10.0
    assert monitor.stale(10.0 + 0.5 * spec.cycle_time_s) is FaultReason.NONE
    assert monitor.stale(5.0) is FaultReason.POSE_STALE
    # one message's freshness, as the heading bias's learner asks it of VehicleDynamics
    timeout = monitor.timeout_s("VehicleDynamics")
    assert monitor.fresh("VehicleDynamics", 10.0 + timeout)
    assert not monitor.fresh("VehicleDynamics", 10.0 + timeout + 1e-6)
    assert not monitor.fresh("VehicleDynamics", 9.99)
    monitor.forget()
    assert monitor.stale(10.0) is FaultReason.POSE_STALE and not monitor.last_accepted_s
    assert not monitor.fresh("VehicleDynamics", 10.0)


# ---- identity on the bus -------------------------------------------------------------------

def test_controller_info_says_once_a_second_which_software_dbc_and_configuration_run(bench):
    from controller.node.identity import config_hash, dbc_hash, package_version

    infos = []
    for _ in range(120):
        for f in bench.core.cycle(bench.t_s):
            d = bench.rx.check(f)
            if isinstance(d, Decoded) and d.name == "ControllerInfo":
                infos.append((bench.t_s, d.values))
        bench.k += 1
    assert [t for t, _ in infos] == pytest.approx([0.0, 1.0, 2.0])
    values = infos[0][1]
    major, minor, patch = (int(v) for v in package_version().split(".")[:3])
    assert (values["SwVersionMajor"], values["SwVersionMinor"], values["SwVersionPatch"]) == \
        (major, minor, patch)
    assert values["DbcHash"] == int(dbc_hash()[:4], 16)
    assert values["ConfigHash"] == int(config_hash(SETUP)[:4], 16)
    assert values["Profile"] == int(SETUP.profile == "tubesteer") and values["Shadow"] == 0
    other = dataclasses.replace(SETUP, vehicle=dataclasses.replace(SETUP.vehicle, mass_kg=1500.0))
    assert config_hash(other) != config_hash(SETUP)


@pytest.mark.parametrize(("text", "numbers"), [("0.2.0", (0, 2, 0)), ("1.13.7rc1", (1, 13, 7)),
                                               ("99.99.99", (15, 63, 63)),
                                               ("unknown (not installed)", (0, 0, 0))])
def test_version_numbers_fit_the_frame(text: str, numbers: tuple[int, int, int]):
    from controller.node.identity import version_numbers

    assert version_numbers(text) == numbers


def test_an_error_in_learning_the_pose_s_latency_is_counted_and_the_node_steers_on(bench,
                                                                                   monkeypatch):
    from controller.node.pose_latency import PoseLatency

    def fails(self, t_s, heading_rad):
        raise FloatingPointError("the estimate's sums went bad")

    monkeypatch.setattr(PoseLatency, "on_pose", fails)
    cycles = bench.run(0.5)
    assert cycles[-1].mode is Mode.ACTIVE
    assert bench.core.counts["learning_errors"] >= 10
