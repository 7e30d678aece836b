"""The EPS's own acceptance of SteeringCommand: angle and rate limits, whatever the sender does.

Every limit is tested at the limit and one quantum of the wire past it, in both signs. The wire
carries SteerAngleCmd in quanta of 2e-5 rad (the DBC's scale), so "at the limit" is the largest
whole number of quanta within it: 15 deg/s is 261 quanta per 20 ms cycle (261.8 exactly), 130
per 10 ms, 523 per two cycles (523.6); 25 deg is 21816 quanta (21816.6).
"""

from __future__ import annotations

import math

import can
import pytest

from dbc.codec import Sender, load_database
from dbc.e2e import e2e_p01_crc
from plant_emulator.actuator import ActuatorParams
from plant_emulator.config import DriverParams, PlantConfig
from plant_emulator.eps_states import ActuatorMode
from plant_emulator.node import PlantNode
from plant_emulator.sensors import SensorParams

DB = load_database()
Q = 2e-5  # SteerAngleCmd resolution [rad]
T = 0.02  # SteeringCommand cycle time [s]
RATE = math.radians(15.0)  # the EPS's command rate limit [rad/s]
STEP_Q = 261  # the largest step in one cycle [quanta]
ANGLE_Q = 21816  # the largest |angle| within 25 deg [quanta]


class Eps:
    """A plant node whose driver engaged at t = 0, fed commands given in whole quanta.

    The wheel rests at exactly 0 until a command is accepted (Ready: the driver holds straight).
    """

    def __init__(self, actuator: ActuatorParams | None = None) -> None:
        quiet = SensorParams(steer_angle_noise_rad=0.0, steer_rate_noise_radps=0.0)
        self.node = PlantNode(PlantConfig(sensors=quiet, driver=DriverParams(engage_at_s=0.0),
                                          actuator=actuator or ActuatorParams()))
        self.tx = Sender(DB)
        self.wait(0.1)

    def send(self, quanta: int, enable: bool = True, at_s: float | None = None) -> str:
        """Hand over a valid frame at plant time ``at_s`` [s] (now if None); the verdict's
        outcome, or its reason if rejected. The raw value may lie up to half a quantum past
        the DBC's range (which the codec accepts and ``Sender.pack`` refuses)."""
        data = bytearray(self.tx.pack("SteeringCommand", {"SteerEnable": int(enable),
                                                          "SteerAngleCmd": 0.0}).data)
        data[2:4] = quanta.to_bytes(2, "little", signed=True)
        data[0] = e2e_p01_crc(DB.spec("SteeringCommand").data_id, bytes(data[1:]))
        msg = can.Message(arbitration_id=0x80, is_extended_id=False, data=data, dlc=8)
        verdict = self.node.on_frame(msg, self.node.time_s if at_s is None else at_s)
        return verdict.reason or verdict.outcome

    def wait(self, seconds: float) -> None:
        self.node.advance(self.node.time_s + seconds)

    @property
    def wheel_rad(self) -> float:
        return self.node.ground_truth().steer_angle_loop_rad

    @property
    def command_rad(self) -> float:
        return self.node.ground_truth().command_angle_rad


def _active_at(quanta: int = 0, actuator: ActuatorParams | None = None) -> Eps:
    """Active, following ``quanta``, reached in limit-respecting steps; the last accepted just
    now."""
    eps = Eps(actuator)
    angle = 0
    assert eps.send(angle) == "accepted"
    while angle != quanta:
        eps.wait(T)
        angle += max(-STEP_Q, min(STEP_Q, quanta - angle))
        assert eps.send(angle) == "accepted", angle
    return eps


@pytest.mark.parametrize("sign", [1, -1])
@pytest.mark.parametrize(("limit_deg", "limit_q"), [(25.0, ANGLE_Q), (1.0, 872)])
def test_angle_at_the_limit_is_accepted_and_one_quantum_past_refused(sign, limit_deg, limit_q):
    eps = _active_at(sign * (limit_q - 100),
                     ActuatorParams(command_angle_limit_rad=math.radians(limit_deg)))
    eps.wait(T)
    assert eps.send(sign * (limit_q + 1)) == "ANGLE_LIMIT"
    assert eps.send(sign * limit_q) == "accepted"
    assert eps.command_rad == pytest.approx(sign * limit_q * Q, abs=1e-12)


@pytest.mark.parametrize("sign", [1, -1])
@pytest.mark.parametrize(("elapsed_s", "limit_q"), [(T, STEP_Q), (T / 2, 130), (2 * T, 523)])
def test_step_at_the_rate_is_accepted_and_one_quantum_past_refused(sign, elapsed_s, limit_q):
    # One cycle after the last accepted command 261 quanta, half a cycle after it 130: the step
    # is in proportion to the time since the last accepted command (rate x elapsed time). Two
    # cycles after it (one frame lost) 523, so the next frame of a ramp catches up.
    eps = _active_at(-sign * 1000)
    eps.wait(elapsed_s)
    assert eps.send(-sign * 1000 + sign * (limit_q + 1)) == "STEP_LIMIT"
    assert eps.send(-sign * 1000 + sign * limit_q) == "accepted"


@pytest.mark.parametrize("sign", [1, -1])
def test_frames_at_one_time_stamp_add_up_to_no_step(sign):
    eps = _active_at(0)
    eps.wait(T)
    assert eps.send(sign * STEP_Q) == "accepted"
    # Ten more at the same time stamp, each 0.3 deg further: none of them moves the wheel.
    assert [eps.send(sign * STEP_Q * k) for k in range(2, 12)] == ["STEP_LIMIT"] * 10
    assert eps.send(sign * (STEP_Q + 1)) == "STEP_LIMIT"
    assert eps.send(sign * STEP_Q) == "accepted"  # the same angle again: no step
    # a frame stamped before the last accepted one gets no step either
    assert eps.send(sign * (STEP_Q + 1), at_s=eps.node.time_s - T) == "STEP_LIMIT"
    assert eps.command_rad == pytest.approx(sign * STEP_Q * Q, abs=1e-12)


def test_commands_10_ms_apart_each_0p3_deg_further_move_the_wheel_at_15_deg_per_s_at_most():
    eps = _active_at(0)
    start_s = eps.node.time_s
    angle = 0
    for _ in range(100):  # 1 s
        eps.wait(T / 2)
        if eps.send(angle + STEP_Q) == "accepted":
            angle += STEP_Q
    # Every other frame (20 ms apart) is accepted; the command and the wheel move at 15 deg/s.
    assert eps.command_rad <= RATE * (eps.node.time_s - start_s) + 1e-12
    assert eps.wheel_rad <= RATE * (eps.node.time_s - start_s)
    assert eps.node.rejections() == {"STEP_LIMIT": 50}


@pytest.mark.parametrize("sign", [1, -1])
def test_a_released_frame_is_never_the_step_reference(sign):
    # Released long enough for the rate alone to allow 20 deg (30 deg in 2 s); a released
    # frame at 20 deg, then an enabled one at 20 deg: the wheel (at 0) is the reference, so
    # the second is refused and the wheel does not slew 0 -> 20 deg.
    eps = _active_at(0)
    assert eps.send(0, enable=False) == "released"
    eps.wait(2.0)
    far = sign * round(math.radians(20.0) / Q)
    assert eps.send(far, enable=False) == "released"
    eps.wait(T)
    assert eps.send(far) == "STEP_LIMIT"
    # After a release two cycles' steps from the wheel (see the next test), 523.6 quanta,
    # whatever the released frames said.
    assert eps.send(sign * 600, enable=False) == "released"
    eps.wait(T)
    assert eps.send(sign * 524) == "STEP_LIMIT"
    assert eps.send(sign * 523) == "accepted"
    assert eps.wheel_rad == 0.0


@pytest.mark.parametrize("sign", [1, -1])
def test_engaging_is_checked_against_the_wheel_at_the_limit_and_one_quantum_past(sign):
    # Ready, the wheel at rest at 0, no command yet: from the wheel, one cycle's step plus one
    # more (the controller's released frames follow the measured angle, not the wheel), 2 x
    # 0.3 deg = 523.6 quanta.
    eps = Eps()
    assert eps.node.mode is ActuatorMode.READY
    assert eps.send(sign * 524) == "STEP_LIMIT"
    assert eps.send(sign * 523) == "accepted"
    assert eps.node.mode is ActuatorMode.ACTIVE


@pytest.mark.parametrize("sign", [1, -1])
def test_a_release_between_frames_at_one_time_stamp_adds_no_step(sign):
    eps = _active_at(0)
    eps.wait(T)
    assert eps.send(0) == "accepted"
    assert eps.send(0, enable=False) == "released"
    assert eps.send(sign) == "STEP_LIMIT"  # one quantum, well within reach of the wheel
    assert eps.send(0) == "accepted"


def test_releasing_and_engaging_every_millisecond_cannot_outrun_the_rate():
    # An EPS without dead time or lag, whose wheel would follow a command at its own 30 deg/s:
    # every 1 ms a released frame and an enabled one as far from the wheel as allowed after a
    # release. Measured from the last accepted command, the wheel still moves at 15 deg/s.
    eps = _active_at(0, ActuatorParams(dead_time_s=0.0, time_constant_s=0.0))
    start_s = eps.node.time_s
    for _ in range(200):
        eps.wait(0.001)
        wheel_q = round(eps.wheel_rad / Q)
        eps.send(wheel_q, enable=False)
        # as far as after a release, else the farthest the plant takes (13 quanta in 1 ms)
        for reach in (523, *range(20, -1, -1)):
            if eps.send(wheel_q + reach) == "accepted":
                break
        assert eps.wheel_rad <= RATE * (eps.node.time_s - start_s) + 1e-12
    assert eps.wheel_rad > 0.9 * RATE * (eps.node.time_s - start_s)


@pytest.mark.parametrize("sign", [1, -1])
def test_after_a_timeout_the_wheel_is_the_reference_not_the_old_command(sign):
    # Silent past the command timeout: the EPS holds, then returns the wheel to centre. A
    # command at the old angle would slew the wheel back from where it went; only a step
    # from the wheel resumes.
    eps = _active_at(sign * 3000)
    eps.wait(1.5)
    assert eps.node.mode is ActuatorMode.RETURN_TO_CENTRE
    assert abs(eps.wheel_rad) < 2 * STEP_Q * Q
    assert eps.send(sign * 3000) == "STEP_LIMIT"
    # A frame stamped past the timeout is checked against the wheel even before the node's
    # clock has caught up with it (a late tick in real time).
    eps = _active_at(sign * 3000)
    for _ in range(25):  # 0.5 s: the wheel settles at the command
        eps.wait(T)
        assert eps.send(sign * 3000) == "accepted"
    assert eps.send(sign * (3000 + 1000), at_s=eps.node.time_s + 0.5) == "STEP_LIMIT"
    assert eps.send(sign * (3000 + STEP_Q), at_s=eps.node.time_s + 0.5) == "accepted"


@pytest.mark.parametrize("sign", [1, -1])
def test_limits_that_fall_on_a_quantum_accept_a_command_exactly_at_them(sign):
    """An angle limit of exactly 872 quanta and a rate of exactly 250 quanta a cycle: the
    command exactly at each is accepted (the float tolerance is on the accepting side), one
    quantum past it refused; so is the step from the wheel after a release (two cycles' worth)."""
    rate = 250 * Q / T
    actuator = ActuatorParams(command_angle_limit_rad=872 * Q, command_rate_limit_radps=rate)
    eps = Eps(actuator)
    for angle in (0, 250, 500, 750):
        assert eps.send(sign * angle) == "accepted"
        eps.wait(T)
    assert eps.send(sign * 873) == "ANGLE_LIMIT"
    assert eps.send(sign * 872) == "accepted"
    eps = Eps(actuator)
    assert eps.send(0) == "accepted"
    eps.wait(T)
    assert eps.send(sign * 251) == "STEP_LIMIT"
    assert eps.send(sign * 250) == "accepted"
    assert eps.send(0, enable=False) == "released"
    eps.wait(1.0)  # the wheel settles where it was left
    start = round(eps.wheel_rad / Q)
    assert eps.send(start + sign * 501) == "STEP_LIMIT"
    assert eps.send(start + sign * 500) == "accepted"


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_the_driver_s_torque_at_the_eps_threshold_takes_the_wheel_in_either_direction(sign):
    from plant_emulator.driver import DriverEvent

    threshold = ActuatorParams().driver_override_torque_nm
    for torque, verdict in ((threshold, "DRIVER_OVERRIDE"), (threshold - 0.01, "accepted")):
        eps = Eps()
        events = (DriverEvent(at_s=0.15, duration_s=1.0, steer_torque_nm=sign * torque),)
        eps.node = PlantNode(PlantConfig(
            sensors=SensorParams(steer_angle_noise_rad=0.0, steer_rate_noise_radps=0.0),
            driver=DriverParams(engage_at_s=0.0, events=events)))
        eps.wait(0.2)
        assert eps.send(0) == verdict, torque


@pytest.mark.parametrize("sign", [1, -1])
def test_at_exactly_the_command_timeout_the_last_command_is_still_the_reference(sign):
    """Four frames lost: the next comes exactly one command timeout (0.1 s) after the last
    accepted one, and may step as far as the rate allows over that time (5 steps); after the
    timeout the wheel is the reference (two cycles' step)."""
    eps = _active_at(0)
    eps.wait(0.1)
    assert eps.send(sign * 5 * STEP_Q) == "accepted"
    eps = _active_at(0)
    eps.wait(0.1 + 0.001)
    assert eps.send(sign * 5 * STEP_Q) == "STEP_LIMIT"
