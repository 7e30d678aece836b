"""The plant node's core (no bus): frame schedule, E2E, command acceptance, timeout, faults."""

from __future__ import annotations

import itertools
import math
from collections import defaultdict
from dataclasses import replace

import can
import pytest

from dbc.codec import Decoded, Receiver, Sender, load_database
from dbc.e2e import e2e_p01_crc
from plant_emulator.actuator import ActuatorFaultMode, ActuatorParams
from plant_emulator.config import DriverParams, PlantConfig
from plant_emulator.eps_states import ActuatorFaultCode, ActuatorMode
from plant_emulator.node import PlantNode
from plant_emulator.sensors import SensorParams

DB = load_database()
QUIET = SensorParams(speed_noise_mps=0.0, yaw_rate_noise_radps=0.0, lat_accel_noise_mps2=0.0,
                     steer_angle_noise_rad=0.0, steer_rate_noise_radps=0.0,
                     position_noise_m=0.0, heading_noise_rad=0.0)
STEP_RAD = math.radians(0.3)  # 15 deg/s over one 20 ms cycle


def _decode_all(frames):
    rx = Receiver(DB)
    out = []
    for f in frames:
        r = rx.check(f)
        assert isinstance(r, Decoded), r
        out.append(r)
    return out


class Driver:
    """Steps a node one command cycle at a time, playing the controller by hand."""

    def __init__(self, config: PlantConfig | None = None):
        self.node = PlantNode(config or PlantConfig(sensors=QUIET))
        self.tx = Sender(DB)
        self.frames: list[can.Message] = list(self.node.advance(0.0))

    def send(self, angle: float, enable: bool = True):
        msg = self.tx.pack("SteeringCommand", {"SteerEnable": int(enable),
                                               "SteerAngleCmd": round(angle / 2e-5) * 2e-5})
        return self.node.on_frame(msg, self.node.time_s)

    def raw(self, msg: can.Message):
        return self.node.on_frame(msg, self.node.time_s)

    def cycle(self):
        self.frames += self.node.advance(self.node.time_s + 0.02)

    def run_until(self, t_s: float, angle: float | None = None, enable: bool = True):
        while self.node.time_s < t_s - 1e-9:
            if angle is not None:
                self.send(angle, enable)
            self.cycle()

    def status(self):
        """Decoded SteeringStatus frames as (time, values)."""
        return [(d.timestamp, d.values) for d in _decode_all(self.frames)
                if d.name == "SteeringStatus"]


def test_frames_on_their_cycle_times_with_valid_counters_and_crcs():
    node = PlantNode(PlantConfig())
    frames = node.advance(0.0) + node.advance(0.5) + node.advance(1.0)
    decoded = _decode_all(frames)  # every CRC and every counter step checks out
    times = defaultdict(list)
    counters = defaultdict(list)
    for d in decoded:
        times[d.name].append(d.timestamp)
        counters[d.name].append(d.counter)
    for name, period, n in (("VehicleDynamics", 0.01, 101), ("SteeringStatus", 0.01, 101),
                            ("PosePosition", 0.02, 51), ("PoseHeading", 0.02, 51),
                            ("DriverRequest", 0.05, 21)):
        assert times[name] == pytest.approx([k * period for k in range(n)], abs=1e-12), name
        assert counters[name] == [k % 16 for k in range(n)], name
    assert all(f.timestamp <= g.timestamp for f, g in itertools.pairwise(frames))
    # The two frames of one pose: same counter, PosePosition first.
    ids = [f.arbitration_id for f in frames]
    for i, f in enumerate(frames):
        if f.arbitration_id == 0x120:
            assert ids[i + 1] == 0x121
            assert (f.data[1] & 0x0F) == (frames[i + 1].data[1] & 0x0F)
    assert {f.arbitration_id for f in frames} == {0x100, 0x110, 0x120, 0x121, 0x130}


def test_advance_returns_each_frame_once_and_never_goes_back():
    node = PlantNode(PlantConfig())
    first = node.advance(0.05)
    assert node.advance(0.05) == [] and node.advance(0.01) == []
    assert node.time_s == pytest.approx(0.05)
    assert len(first) == 6 * 2 + 3 * 2 + 2  # 10 ms x6, pose pairs x3, driver x2


def test_latency_delays_the_frame_not_its_content():
    base = PlantConfig(sensors=replace(QUIET, seed=1))
    late = replace(base, sensors=replace(base.sensors, dynamics_latency_s=0.004,
                                         pose_latency_s=0.015))
    a, b = PlantNode(base).advance(1.0), PlantNode(late).advance(1.015)
    dyn_a = [f for f in a if f.arbitration_id == 0x100]
    dyn_b = [f for f in b if f.arbitration_id == 0x100][: len(dyn_a)]
    assert [f.timestamp for f in dyn_b] == pytest.approx([f.timestamp + 0.004 for f in dyn_a])
    assert [bytes(f.data) for f in dyn_b] == [bytes(f.data) for f in dyn_a]
    pose_b = [f.timestamp for f in b if f.arbitration_id == 0x121]
    assert pose_b == pytest.approx([0.015 + 0.02 * k for k in range(51)])


def test_commands_are_followed_only_after_engagement():
    d = Driver()
    assert d.send(0.01).reason == "NOT_ENGAGED"  # t = 0, the driver engages at 0.5 s
    assert d.send(0.0, enable=False).outcome == "released"
    d.run_until(0.5, angle=0.0, enable=False)
    assert d.node.mode is ActuatorMode.READY
    angle = 0.0
    while d.node.time_s < 1.5:
        angle = min(angle + 0.9 * STEP_RAD, math.radians(2.0))
        assert d.send(angle).outcome == "accepted"
        d.cycle()
    assert d.node.mode is ActuatorMode.ACTIVE
    d.run_until(2.5, angle=angle)
    truth = d.node.ground_truth()
    assert truth.steer_angle_rad == pytest.approx(math.radians(2.0), abs=2e-5)  # one quantum
    assert truth.yaw_rate_radps > 0.05  # the car turns left
    assert d.node.rejections() == {"NOT_ENGAGED": 1}
    last = d.status()[-1][1]
    assert last["ActuatorState"] == ActuatorMode.ACTIVE
    assert last["SteerAngleMeas"] == pytest.approx(math.radians(2.0), abs=2e-5)
    # The latched NotEngaged reason of t = 0 was cleared by the engagement.
    assert last["ActuatorFault"] == ActuatorFaultCode.NONE


def _engaged_driver(config: PlantConfig | None = None) -> Driver:
    d = Driver(config)
    d.run_until(0.6, angle=0.0, enable=False)
    d.run_until(0.8, angle=0.0)
    return d


def test_bad_stale_and_out_of_limit_commands_are_rejected_and_counted():
    d = _engaged_driver()
    tx = d.tx
    good = tx.pack("SteeringCommand", {"SteerEnable": 1, "SteerAngleCmd": 0.002})
    assert d.raw(good).outcome == "accepted"
    d.cycle()
    assert d.raw(good).reason == "COUNTER_REPEATED"  # a stale frame replayed
    flipped = bytearray(tx.pack("SteeringCommand", {"SteerEnable": 1,
                                                    "SteerAngleCmd": 0.002}).data)
    flipped[3] ^= 0x10
    assert d.raw(can.Message(arbitration_id=0x80, is_extended_id=False, data=flipped,
                             dlc=8)).reason == "BAD_CRC"
    assert d.raw(can.Message(arbitration_id=0x80, is_extended_id=False,
                             data=good.data[:6], dlc=6)).reason == "WRONG_LENGTH"
    d.cycle()
    # One step too far: 0.3 deg per cycle is the limit (the reference is the last valid frame).
    assert d.send(0.002 + STEP_RAD * 2.2).reason == "STEP_LIMIT"
    d.cycle()
    for _ in range(3):
        tx.next_counter("SteeringCommand")
        tx.pack("SteeringCommand", {"SteerEnable": 1, "SteerAngleCmd": 0.0})  # never sent
    assert d.send(0.002).reason == "COUNTER_JUMPED"
    assert d.send(0.002).outcome == "accepted"  # in sequence again
    d.cycle()
    # A raw value beyond the DBC range of +/-25 deg (the codec refuses to pack it).
    beyond = bytearray(good.data)
    beyond[1] = (beyond[1] & 0xF0) | tx.next_counter("SteeringCommand")
    beyond[2:4] = (30000).to_bytes(2, "little", signed=True)
    beyond[0] = e2e_p01_crc(DB.spec("SteeringCommand").data_id, bytes(beyond[1:]))
    tx.next_counter("SteeringCommand")
    assert d.raw(can.Message(arbitration_id=0x80, is_extended_id=False, data=beyond,
                             dlc=8)).reason == "OUT_OF_RANGE"
    # Frames that are not commands: unknown ids are rejected, known ones ignored; neither
    # counts as a rejected command.
    assert d.raw(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8),
                             dlc=8)).reason == "UNKNOWN_ID"
    status_frame = Sender(DB).pack("ControllerStatus", {
        "ControllerMode": 2, "FaultReason": 0, "SolverStatus": 1, "SolveTime": 0.001,
        "LateralErrorEst": 0.0, "ActiveConstraints": 0, "SlackUsed": 0})
    assert d.raw(status_frame).outcome == "ignored"
    d.cycle()
    assert d.node.rejections() == {"COUNTER_REPEATED": 1, "BAD_CRC": 1, "WRONG_LENGTH": 1,
                                   "STEP_LIMIT": 1, "COUNTER_JUMPED": 1, "OUT_OF_RANGE": 1,
                                   "UNKNOWN_ID": 1}
    assert d.node.reject_count == 6
    last = d.status()[-1][1]
    assert last["CmdRejectCount"] == 6
    assert last["ActuatorFault"] == ActuatorFaultCode.COMMAND_REJECTED
    # None of the rejected commands moved the wheel off the last accepted 0.002 rad.
    assert d.node.ground_truth().command_angle_rad == pytest.approx(0.002, abs=1e-9)


def test_command_beyond_a_configured_angle_limit_is_rejected():
    cfg = PlantConfig(sensors=QUIET, actuator=ActuatorParams(
        command_angle_limit_rad=math.radians(1.0)))
    d = _engaged_driver(cfg)
    angle = 0.0
    for _ in range(5):
        angle += 0.9 * STEP_RAD
        verdict = d.send(angle)
        d.cycle()
    assert verdict.reason == "ANGLE_LIMIT"


def test_timeout_holds_then_returns_to_centre_at_the_rate_limit_then_resumes():
    d = _engaged_driver()
    angle = 0.0
    while angle < math.radians(5.0):
        angle = min(angle + 0.9 * STEP_RAD, math.radians(5.0))
        d.send(angle)
        d.cycle()
    d.run_until(2.0, angle=angle)
    silent_from = d.node.time_s - 0.02  # the last command came at the start of the last cycle
    d.run_until(3.0)  # the controller goes silent
    status = [(t, v) for t, v in d.status() if t >= 1.9]
    state_at = {round(t, 3): v["ActuatorState"] for t, v in status}
    timeout, hold = 0.1, 0.2
    assert state_at[round(silent_from + timeout, 3)] == ActuatorMode.ACTIVE
    t_hold = min(t for t, v in status if v["ActuatorState"] == ActuatorMode.HOLD_ON_TIMEOUT)
    t_return = min(t for t, v in status if v["ActuatorState"] == ActuatorMode.RETURN_TO_CENTRE)
    assert t_hold == pytest.approx(silent_from + timeout + 0.01, abs=1e-9)
    assert t_return == pytest.approx(t_hold + hold, abs=0.011)
    held = [v["SteerAngleMeas"] for t, v in status if t_hold <= t < t_return]
    assert max(held) - min(held) < 1e-4  # holding (the last dead-time samples still settle)
    ret = [(t, v["SteerAngleMeas"]) for t, v in status if t >= t_return]
    # Back towards zero at the actuator's rate limit while far from zero (after the dead time).
    (ta, aa), (tb, ab) = ret[8], ret[12]
    assert (aa - ab) / (tb - ta) == pytest.approx(math.radians(30.0), rel=0.02)
    assert abs(ret[-1][1]) < 1e-3
    assert all(v["ActuatorFault"] == ActuatorFaultCode.COMMAND_TIMEOUT
               for t, v in status if t >= t_hold)
    # The wheel has left the last valid command: a step from that command would slew it back
    # (5 deg at 30 deg/s); a valid command within its step from the wheel resumes.
    assert d.send(angle - STEP_RAD).reason == "STEP_LIMIT"
    assert d.send(d.node.ground_truth().steer_angle_loop_rad + STEP_RAD).outcome == "accepted"
    assert d.node.mode is ActuatorMode.ACTIVE


def test_release_and_disengagement():
    cfg = PlantConfig(sensors=QUIET, driver=DriverParams(engage_at_s=0.5, disengage_at_s=1.5))
    d = _engaged_driver(cfg)
    d.run_until(1.0, angle=0.004)
    assert d.send(0.004, enable=False).outcome == "released"
    assert d.node.mode is ActuatorMode.READY
    d.run_until(1.6, angle=0.004)
    assert d.node.mode is ActuatorMode.OFF
    assert d.send(0.004).reason == "NOT_ENGAGED"
    assert d.status()[-1][1]["ActuatorState"] == ActuatorMode.OFF


def test_stuck_actuator_reports_a_fault_and_refuses_commands():
    cfg = PlantConfig(sensors=QUIET, actuator=ActuatorParams(fault=ActuatorFaultMode.STUCK,
                                                             fault_at_s=1.0))
    d = _engaged_driver(cfg)
    angle = 0.0
    while d.node.time_s < 1.2:
        angle += 0.9 * STEP_RAD
        d.send(angle)
        d.cycle()
    stuck_at = d.node.ground_truth().steer_angle_rad
    assert d.send(angle).reason == "ACTUATOR_FAULT"
    d.run_until(1.5)
    assert d.node.ground_truth().steer_angle_rad == stuck_at
    last = d.status()[-1][1]
    assert last["ActuatorState"] == ActuatorMode.FAULT
    assert last["ActuatorFault"] == ActuatorFaultCode.STUCK


def test_offset_fault_is_visible_in_the_truth_only():
    cfg = PlantConfig(sensors=QUIET, actuator=ActuatorParams(
        fault=ActuatorFaultMode.OFFSET, fault_at_s=0.0, fault_offset_rad=math.radians(1.0)))
    d = _engaged_driver(cfg)
    d.run_until(1.5, angle=0.0)
    truth = d.node.ground_truth()
    assert truth.steer_angle_loop_rad == pytest.approx(0.0, abs=1e-9)
    assert truth.steer_angle_rad == pytest.approx(math.radians(1.0))
    assert d.status()[-1][1]["SteerAngleMeas"] == 0.0
    assert truth.yaw_rate_radps > 0.01  # the car pulls left


def test_ground_truth_samples_every_10_ms_and_not_on_the_bus():
    node = PlantNode(PlantConfig())
    frames = node.advance(0.3)
    samples = node.pop_truth_samples()
    assert [s.time_s for s in samples] == pytest.approx([0.01 * k for k in range(31)])
    assert node.pop_truth_samples() == []
    plant_ids = {DB.spec(n).frame_id for n in ("VehicleDynamics", "SteeringStatus",
                                               "PosePosition", "PoseHeading", "DriverRequest")}
    assert {f.arbitration_id for f in frames} <= plant_ids
    assert samples[-1].vx_mps == pytest.approx(60 / 3.6, rel=1e-3)
    assert '"lat_accel_mps2"' in samples[-1].to_json()


def test_state_and_fault_codes_match_the_dbc_value_tables():
    msg = DB.cantools.get_message_by_name("SteeringStatus")
    for enum_cls, signal in ((ActuatorMode, "ActuatorState"),
                             (ActuatorFaultCode, "ActuatorFault")):
        choices = msg.get_signal_by_name(signal).choices
        assert {int(k): str(v) for k, v in choices.items()} == {
            m.value: "".join(p.capitalize() for p in m.name.split("_")) for m in enum_cls}
