"""The emulated driver's hands and feet: the torque and the brake on the bus on schedule, the EPS
giving the wheel up at its own threshold (at it, not just below it), the torque's deflection
through the angle loop, and the brake slowing the car."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dbc.codec import Decoded, Receiver, Sender, load_database
from plant_emulator.actuator import ActuatorParams
from plant_emulator.config import DriverParams, PlantConfig
from plant_emulator.driver import DriverEvent
from plant_emulator.eps_states import ActuatorFaultCode, ActuatorMode
from plant_emulator.node import PlantNode
from plant_emulator.sensors import SensorParams

DB = load_database()
QUIET = SensorParams(steer_angle_noise_rad=0.0, steer_rate_noise_radps=0.0,
                     speed_noise_mps=0.0)
EPS_OVERRIDE_NM = ActuatorParams().driver_override_torque_nm


def node_with(*events: DriverEvent) -> PlantNode:
    return PlantNode(PlantConfig(sensors=QUIET,
                                 driver=DriverParams(engage_at_s=0.0, events=events)))


class Steering:
    """Enabled commands at a fixed angle every 20 ms, each checked by the plant."""

    def __init__(self, node: PlantNode, angle_rad: float = 0.0) -> None:
        self.node, self.angle, self.tx = node, angle_rad, Sender(DB)
        self.verdicts: list[tuple[float, str]] = []
        self.frames: list = []

    def run(self, until_s: float) -> None:
        while self.node.time_s < until_s - 1e-9:
            self.frames += self.node.advance(self.node.time_s + 0.02)
            msg = self.tx.pack("SteeringCommand", {"SteerEnable": 1,
                                                   "SteerAngleCmd": self.angle})
            verdict = self.node.on_frame(msg, self.node.time_s)
            self.verdicts.append((self.node.time_s, verdict.reason or verdict.outcome))


def test_the_driver_request_carries_the_torque_and_the_brake_on_schedule() -> None:
    node = node_with(DriverEvent(1.0, 0.5, steer_torque_nm=2.0), DriverEvent(2.0, 0.5, brake=True),
                     DriverEvent(3.0, 0.2, engage_request=False))
    rx = Receiver(DB)
    frames = node.advance(4.0)
    seen = {}
    for f in frames:
        d = rx.check(f)
        if isinstance(d, Decoded) and d.name == "DriverRequest":
            seen[round(f.timestamp, 3)] = (d.values["EngageRequest"], d.values["BrakePressed"],
                                           d.values["DriverSteerTorque"])
    assert seen[0.95] == (1, 0, 0.0) and seen[1.0] == (1, 0, 2.0) and seen[1.45] == (1, 0, 2.0)
    assert seen[1.5] == (1, 0, 0.0)
    assert seen[2.0] == (1, 1, 0.0) and seen[2.5] == (1, 0, 0.0)
    assert seen[3.0] == (0, 0, 0.0) and seen[3.15] == (0, 0, 0.0) and seen[3.2] == (1, 0, 0.0)


@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["left", "right"])
@pytest.mark.parametrize(("torque", "gives_up"), [(EPS_OVERRIDE_NM, True),
                                                 (EPS_OVERRIDE_NM - 0.001, False)],
                         ids=["at-the-threshold", "just-below"])
def test_the_eps_gives_the_wheel_to_the_driver_at_its_threshold(torque: float, gives_up: bool,
                                                                sign: float) -> None:
    node = node_with(DriverEvent(1.0, 0.5, steer_torque_nm=sign * torque))
    steering = Steering(node)
    steering.run(0.9)
    assert node.mode is ActuatorMode.ACTIVE
    steering.run(1.4)
    during = [v for t, v in steering.verdicts if 1.0 < t < 1.5]
    if gives_up:
        assert node.mode is ActuatorMode.READY
        assert node.fault is ActuatorFaultCode.DRIVER_OVERRIDE
        assert set(during) == {"DRIVER_OVERRIDE"}
    else:
        assert node.mode is ActuatorMode.ACTIVE
        assert set(during) == {"accepted"}
    steering.run(2.0)  # the hands let go: the EPS follows commands again
    assert node.mode is ActuatorMode.ACTIVE and steering.verdicts[-1][1] == "accepted"


def test_the_torque_moves_the_wheel_by_the_angle_loop_s_compliance() -> None:
    node = node_with(DriverEvent(1.0, 2.0, steer_torque_nm=2.0))
    steering = Steering(node)
    steering.run(0.9)
    assert node.ground_truth().steer_angle_rad == pytest.approx(0.0, abs=1e-9)
    steering.run(2.5)
    deflection = ActuatorParams().steer_compliance_radpnm * 2.0
    assert node.ground_truth().steer_angle_rad == pytest.approx(deflection, rel=1e-3)


def test_the_brake_slows_the_car_and_the_speed_hold_takes_over_after() -> None:
    """1.5 m/s^2 asked, within what the drive axle gives on a dry road (about 1.9): delivered."""
    node = node_with(DriverEvent(1.0, 1.0, brake=True, brake_decel_mps2=1.5))
    node.advance(1.0)
    v0 = node.ground_truth().vx_mps
    node.advance(2.0)
    assert v0 - node.ground_truth().vx_mps == pytest.approx(1.5, rel=0.03)
    node.advance(20.0)
    assert node.ground_truth().vx_mps == pytest.approx(v0, abs=0.05)


def test_a_long_brake_stops_the_car_and_never_reverses_it() -> None:
    node = node_with(DriverEvent(1.0, 15.0, brake=True, brake_decel_mps2=8.0))
    speeds = []
    for k in range(1, 17):
        node.advance(float(k))
        speeds.append(node.ground_truth().vx_mps)
    assert min(speeds) >= 0.0
    assert speeds[-1] < 0.6  # stopped (the brake fades out below 0.5 m/s)


def test_no_events_no_torque_no_brake() -> None:
    node = node_with()
    steering = Steering(node)
    steering.run(1.0)
    assert node.ground_truth().steer_angle_rad == 0.0
    assert math.isclose(node.ground_truth().vx_mps, 60.0 / 3.6, rel_tol=1e-9)


def _route_node(xs, ys, speed_kmh: float = 60.0, **initial: float) -> PlantNode:
    from plant_emulator.config import InitialState

    driver = DriverParams(engage_at_s=1e6, route_x_m=tuple(xs), route_y_m=tuple(ys))
    return PlantNode(PlantConfig(sensors=QUIET, driver=driver,
                                 initial=InitialState(speed_mps=speed_kmh / 3.6, **initial)))


def test_the_driver_steers_onto_a_route_and_along_it() -> None:
    """Never engaged, 1 m right of a straight route: the driver's hands bring the car onto it
    and keep it there."""
    xs = [float(x) for x in range(0, 400, 2)]
    node = _route_node(xs, [1.0] * len(xs))
    node.advance(8.0)
    truth = node.ground_truth()
    assert node.mode is ActuatorMode.OFF
    assert truth.y_m == pytest.approx(1.0, abs=0.05)
    assert abs(truth.yaw_rad) < 0.01


def test_the_driver_follows_a_curve_within_a_lane() -> None:
    """A circle of 100 m at 50 km/h (0.2 g): the pure-pursuit driver settles a little outside
    the line (its aim is kinematic; the car understeers), within a quarter of a metre."""
    r = 100.0
    angles = np.linspace(0.0, 1.5 * math.pi, 1000)
    xs, ys = r * np.sin(angles), r - r * np.cos(angles)
    node = _route_node(xs, ys, speed_kmh=50.0)
    worst = 0.0
    for k in range(1, 21):
        node.advance(1.0 * k)
        if k >= 5:
            t = node.ground_truth()
            worst = max(worst, abs(math.hypot(t.x_m, t.y_m - r) - r))
    assert worst < 0.25


def test_without_a_route_the_driver_holds_the_wheel_straight() -> None:
    node = _route_node([], [], y_m=1.0)
    node.advance(3.0)
    assert node.ground_truth().steer_angle_rad == 0.0
    assert node.ground_truth().y_m == pytest.approx(1.0, abs=1e-9)
