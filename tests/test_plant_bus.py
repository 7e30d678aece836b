"""The plant node on a `virtual` bus: lockstep and real-time shells, the truth side channel, the
command line."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections import defaultdict
from pathlib import Path

import can
import pytest

from dbc.bus import open_bus
from dbc.codec import Decoded, Receiver, Sender, load_database
from plant_emulator.config import PlantConfig
from plant_emulator.eps_states import ActuatorMode
from plant_emulator.node import PlantNode
from plant_emulator.sensors import SensorParams
from plant_emulator.shells import run_lockstep, run_realtime
from plant_emulator.truth_sink import JsonLinesTruthSink, open_truth_sink

pytestmark = [pytest.mark.bus, pytest.mark.timeout(30)]
DB = load_database()
ROOT = Path(__file__).resolve().parents[1]
STEP_RAD = math.radians(0.3)


def _channel() -> str:
    return f"virtual:plant-test-{uuid.uuid4().hex[:8]}"


class FakeController(threading.Thread):
    """Answers every PoseHeading with a SteeringCommand that depends on the measured yaw rate, so
    its commands (and so the run) depend on the plant's noisy output. ``silent_after_s`` stops
    the answers; ``bad_at_s`` sends one frame with a flipped bit instead of the command."""

    def __init__(self, spec: str, silent_after_s: float = math.inf,
                 bad_at_s: float | None = None):
        super().__init__(daemon=True)
        self.bus = open_bus(spec)
        self.stop = threading.Event()
        self.silent_after_s, self.bad_at_s = silent_after_s, bad_at_s
        self.tx, self.rx = Sender(DB), Receiver(DB)
        self.engaged = False
        self.yaw_rate = 0.0
        self.angle = 0.0
        self.sent = 0

    def run(self):
        while not self.stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is None:
                continue
            got = self.rx.check(msg)
            if not isinstance(got, Decoded):
                continue
            if got.name == "DriverRequest":
                self.engaged = got.values["EngageRequest"] == 1
            elif got.name == "VehicleDynamics":
                self.yaw_rate = got.values["YawRate"]
            elif got.name == "PoseHeading" and got.timestamp < self.silent_after_s - 1e-9:
                self._answer(got.timestamp)

    def _answer(self, t: float):
        target = math.radians(2.0) * math.sin(2 * math.pi * 0.5 * t) - 0.05 * self.yaw_rate
        # half the EPS's step: its acceptance is by the plant time between frames, which a
        # stall of this host can shorten by milliseconds in a real-time run
        step = max(-0.5 * STEP_RAD, min(0.5 * STEP_RAD, target - self.angle))
        self.angle = round((self.angle + step) / 2e-5) * 2e-5 if self.engaged else 0.0
        msg = self.tx.pack("SteeringCommand", {"SteerEnable": int(self.engaged),
                                               "SteerAngleCmd": self.angle})
        if self.bad_at_s is not None and abs(t - self.bad_at_s) < 1e-6:
            data = bytearray(msg.data)
            data[5] ^= 0x01
            msg = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False,
                              data=data, dlc=8)
        self.bus.send(msg)
        self.sent += 1

    def close(self):
        self.stop.set()
        self.join(timeout=5)
        self.bus.shutdown()


class Listener:
    """A third node that records every frame on the bus, as the harness's recorder would."""

    def __init__(self, spec: str):
        self.bus = open_bus(spec)
        self.frames: list[can.Message] = []
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._stop = threading.Event()
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is not None:
                self.frames.append(msg)

    def close(self) -> list[can.Message]:
        self._stop.set()
        self._thread.join(timeout=5)
        while (msg := self.bus.recv(timeout=0.0)) is not None:  # what is still queued
            self.frames.append(msg)
        self.bus.shutdown()
        return self.frames


def _lockstep_run(config: PlantConfig, duration_s: float, command_wait_s: float = 0.5,
                  **controller_kw):
    spec = _channel()
    plant_bus = open_bus(spec + ",preserve_timestamps=true")
    listener = Listener(spec)
    controller = FakeController(spec, **controller_kw)
    controller.start()
    node = PlantNode(config)
    try:
        summary = run_lockstep(plant_bus, node, duration_s=duration_s,
                               command_wait_s=command_wait_s)
    finally:
        controller.close()
        plant_bus.shutdown()
    return node, summary, listener.close()


def test_lockstep_frames_on_cycle_times_with_valid_e2e_and_the_car_steers():
    node, summary, frames = _lockstep_run(PlantConfig(), 2.0)
    assert summary.stop_reason == "duration" and summary.commands_missed == 0
    plant_frames = [f for f in frames if f.arbitration_id != 0x80]
    assert len(plant_frames) == summary.frames_sent
    rx = Receiver(DB)
    times = defaultdict(list)
    for f in plant_frames:
        got = rx.check(f)
        assert isinstance(got, Decoded), got  # CRC and counter of every frame
        times[got.name].append(got.timestamp)
    for name, period in (("VehicleDynamics", 0.01), ("SteeringStatus", 0.01),
                         ("PosePosition", 0.02), ("PoseHeading", 0.02), ("DriverRequest", 0.05)):
        n = round(2.0 / period) + 1
        assert times[name] == pytest.approx([k * period for k in range(n)], abs=1e-9), name
    assert node.rejections() == {}
    assert node.mode is ActuatorMode.ACTIVE
    assert abs(node.ground_truth().yaw_rad) > 0.005  # the commands reached the wheel


def test_lockstep_bad_command_rejected_and_silence_times_out():
    # Each silent cycle waits out command_wait_s of wall time; keep it short.
    node, _, frames = _lockstep_run(PlantConfig(), 1.9, command_wait_s=0.1, bad_at_s=1.0,
                                    silent_after_s=1.5)
    assert node.rejections() == {"BAD_CRC": 1}
    rx = Receiver(DB)
    status = [d for d in (rx.check(f) for f in frames if f.arbitration_id == 0x110)]
    states = [(d.timestamp, int(d.values["ActuatorState"])) for d in status]
    first = {}
    for t, s in states:
        first.setdefault(s, t)
    assert first[ActuatorMode.ACTIVE] < 1.0
    # The last command answered the 1.48 s frames; 0.1 s later the EPS holds, 0.2 s after that
    # it returns to centre.
    assert first[ActuatorMode.HOLD_ON_TIMEOUT] == pytest.approx(1.59, abs=1e-9)
    assert first[ActuatorMode.RETURN_TO_CENTRE] == pytest.approx(1.79, abs=1e-9)
    assert max(d.values["CmdRejectCount"] for d in status) == 1


def _fingerprint(frames):
    """The plant's frames with their simulated time stamps, and apart (their interleaving with
    the plant's frames at the listener is up to thread scheduling) the controller's frames' bytes
    (its bus stamps them with the wall clock)."""
    plant = [(f.arbitration_id, bytes(f.data), f.timestamp) for f in frames
             if f.arbitration_id != 0x80]
    return plant, [bytes(f.data) for f in frames if f.arbitration_id == 0x80]


def test_lockstep_runs_repeat_bit_for_bit_with_the_same_seed():
    cfg = PlantConfig(sensors=SensorParams(seed=11))
    _, _, a = _lockstep_run(cfg, 1.5)
    _, _, b = _lockstep_run(cfg, 1.5)
    assert _fingerprint(a) == _fingerprint(b)
    assert len(_fingerprint(a)[0]) == 151 * 2 + 76 * 2 + 31
    assert len(set(_fingerprint(a)[1])) > 20  # the commands varied
    _, _, c = _lockstep_run(PlantConfig(sensors=SensorParams(seed=12)), 1.5)
    assert _fingerprint(c) != _fingerprint(a)


def test_realtime_sends_on_schedule_and_stops_on_request():
    spec = _channel()
    plant_bus = open_bus(spec + ",preserve_timestamps=true")
    listener = Listener(spec)
    controller = FakeController(spec)
    controller.start()
    node = PlantNode(PlantConfig())
    try:
        summary = run_realtime(plant_bus, node, duration_s=0.6)
    finally:
        controller.close()
    frames = listener.close()
    assert summary.stop_reason == "duration"
    assert node.time_s == pytest.approx(0.6)
    dyn = [f.timestamp for f in frames if f.arbitration_id == 0x100]
    assert dyn == pytest.approx([0.01 * k for k in range(61)], abs=1e-9)
    assert summary.frames_received >= 1 and node.rejections() == {}

    stop = threading.Event()
    node2 = PlantNode(PlantConfig())
    timer = threading.Timer(0.2, stop.set)
    timer.start()
    summary2 = run_realtime(plant_bus, node2, duration_s=60.0, stop=stop)
    timer.join()
    plant_bus.shutdown()
    assert summary2.stop_reason == "stopped" and node2.time_s < 60.0


def test_truth_side_channel_json_lines_and_udp(tmp_path):
    path = tmp_path / "truth.jsonl"
    spec = _channel()
    bus = open_bus(spec)
    sink = JsonLinesTruthSink(path)
    run_lockstep(bus, PlantNode(PlantConfig()), duration_s=0.2, command_wait_s=0.001,
                 truth=sink)
    sink.close()
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    assert [r["time_s"] for r in rows] == pytest.approx([0.01 * k for k in range(21)])
    assert rows[-1]["vx_mps"] == pytest.approx(60 / 3.6, rel=1e-3)

    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(5.0)
    port = receiver.getsockname()[1]
    udp = open_truth_sink(f"udp://127.0.0.1:{port}")
    run_lockstep(bus, PlantNode(PlantConfig()), duration_s=0.05, command_wait_s=0.001,
                 truth=udp)
    udp.close()
    bus.shutdown()
    got = [json.loads(receiver.recv(65536)) for _ in range(6)]
    receiver.close()
    assert [g["time_s"] for g in got] == pytest.approx([0.0, 0.01, 0.02, 0.03, 0.04, 0.05])
    with pytest.raises(ValueError, match="multicast"):
        open_truth_sink("udp://239.1.2.3:5000")
    with pytest.raises(ValueError, match="udp://HOST:PORT"):
        open_truth_sink("udp://127.0.0.1")


def _cli(*args: str, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "plant_emulator", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def test_command_line_runs_writes_truth_and_refuses_a_bad_scenario(tmp_path):
    scenario = tmp_path / "s.toml"
    scenario.write_text("[road]\nfriction = 0.4\n[sensors]\nseed = 3\n[path]\nwhatever = 1\n")
    truth = tmp_path / "t.jsonl"
    proc = _cli("run", "--bus", _channel(), "--scenario", str(scenario), "--lockstep",
                "--duration", "0.1", "--command-wait", "0.001", "--truth", str(truth))
    out, err = proc.communicate(timeout=25)
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert summary["stop_reason"] == "duration" and summary["sim_time_s"] == pytest.approx(0.1)
    assert len(truth.read_text().splitlines()) == 11

    scenario.write_text("[road]\nfriction = -1\n")
    proc = _cli("run", "--scenario", str(scenario))
    out, err = proc.communicate(timeout=25)
    assert proc.returncode == 2
    assert "[road] friction = -1" in err and "Traceback" not in err


def test_command_line_stops_cleanly_on_sigint(tmp_path):
    truth = tmp_path / "t.jsonl"
    proc = _cli("run", "--bus", _channel(), "--scenario",
                str(ROOT / "plant_emulator" / "plant_defaults.toml"), "--realtime",
                "--duration", "600", "--truth", str(truth))
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and not (truth.exists() and truth.stat().st_size > 0):
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert json.loads(out)["stop_reason"] == "stopped"
