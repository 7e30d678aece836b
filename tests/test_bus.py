"""Bus access: one spec string opens any python-can back end the same way."""

from __future__ import annotations

import json
import os
import textwrap
import uuid
from pathlib import Path

import can
import pytest

from dbc.bus import DEFAULT_MULTICAST_GROUP, BusSpec, open_bus
from dbc.codec import Decoded, Receiver, Sender, load_database

pytestmark = [pytest.mark.bus, pytest.mark.timeout(30)]
DB = load_database()


def _exchange(tx_bus: can.BusABC, rx_bus: can.BusABC, n: int = 25) -> list[Decoded]:
    tx, rx = Sender(DB), Receiver(DB)
    got = []
    for i in range(n):
        tx_bus.send(tx.pack("SteeringCommand", {"SteerEnable": i % 2, "SteerAngleCmd": i * 1e-3}))
        msg = rx_bus.recv(timeout=2.0)
        assert msg is not None, "frame lost"
        result = rx.check(msg)
        assert isinstance(result, Decoded), result
        got.append(result)
    return got


def test_spec_parsing():
    assert BusSpec.parse(None) == BusSpec("virtual", "tubesteer")
    assert BusSpec.parse("socketcan:vcan0") == BusSpec("socketcan", "vcan0")
    assert BusSpec.parse("udp_multicast").channel == DEFAULT_MULTICAST_GROUP
    spec = BusSpec.parse("virtual:x,preserve_timestamps=true,rx_queue_size=10")
    assert spec.options == {"preserve_timestamps": True, "rx_queue_size": 10}
    assert str(BusSpec.parse("config:car")) == "config:car"
    with pytest.raises(ValueError, match="unknown python-can interface"):
        BusSpec.parse("nosuchbus:0")
    with pytest.raises(ValueError, match="key=value"):
        BusSpec.parse("virtual:x,oops")


def test_virtual_bus_round_trips_frames():
    spec = f"virtual:test-{uuid.uuid4().hex}"
    with open_bus(spec) as a, open_bus(spec) as b:
        got = _exchange(a, b)
    assert [d.counter for d in got] == [i % 16 for i in range(25)]
    assert got[-1].values["SteerAngleCmd"] == pytest.approx(24e-3, abs=2e-5)


def test_python_can_environment_variables_are_honoured(monkeypatch):
    channel = f"env-{uuid.uuid4().hex}"
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", channel)
    with open_bus("config") as a, open_bus(f"virtual:{channel}") as b:
        _exchange(a, b, n=3)


def test_python_can_config_file_and_its_sections_are_honoured(monkeypatch, tmp_path: Path):
    channel = f"file-{uuid.uuid4().hex}"
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    (tmp_path / ".canrc").write_text(
        f"[default]\ninterface = virtual\nchannel = {channel}\nbitrate = 500000\n\n"
        f"[car]\ninterface = virtual\nchannel = {channel}-car\n"
    )
    with open_bus("config") as a, open_bus(f"virtual:{channel}") as b:
        _exchange(a, b, n=3)
    with open_bus("config:car") as a, open_bus(f"virtual:{channel}-car") as b:
        _exchange(a, b, n=3)


_RECEIVER = textwrap.dedent("""
    import json, sys
    from dbc.bus import open_bus
    from dbc.codec import Decoded, Receiver, load_database
    db = load_database(); rx = Receiver(db)
    with open_bus("udp_multicast") as bus:
        print("ready", flush=True)
        got = []
        while len(got) < int(sys.argv[1]):
            msg = bus.recv(timeout=10.0)
            if msg is None:
                break
            r = rx.check(msg)
            got.append([r.counter, r.values["SteerAngleCmd"]] if isinstance(r, Decoded)
                       else [None, r.reason.value])
    print(json.dumps(got), flush=True)
""")
_SENDER = textwrap.dedent("""
    import sys, time
    from dbc.bus import open_bus
    from dbc.codec import Sender, load_database
    tx = Sender(load_database())
    with open_bus("udp_multicast") as bus:
        for i in range(int(sys.argv[1])):
            bus.send(tx.pack("SteeringCommand", {"SteerEnable": 1, "SteerAngleCmd": i * 1e-3}))
            time.sleep(0.005)
""")


def test_udp_multicast_across_two_processes_in_a_private_namespace(netns):
    n = 20
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    receiver = netns.python(_RECEIVER, str(n), env=env)
    try:
        assert receiver.stdout.readline().strip() == "ready", receiver.stderr.read()
        sender = netns.python(_SENDER, str(n), env=env)
        assert sender.wait(timeout=20) == 0, sender.stderr.read()
        out, err = receiver.communicate(timeout=20)
    finally:
        receiver.kill()
    got = json.loads(out.strip().splitlines()[-1])
    assert [c for c, _ in got] == [i % 16 for i in range(n)], err
    assert got[-1][1] == pytest.approx((n - 1) * 1e-3, abs=2e-5)


@pytest.mark.socketcan
def test_socketcan_vcan0_round_trips_frames(vcan0: str):
    with open_bus(f"socketcan:{vcan0}") as a, open_bus(f"socketcan:{vcan0}") as b:
        _exchange(a, b)
