"""A lockstep run through any bus: every frame through it and back before the step goes on,
stamped with the lockstep time, so the same seed gives the same run on any bus."""

from __future__ import annotations

import os
import socket
import threading
from dataclasses import replace
from pathlib import Path

import can
import pytest

from controller.node.params import profile_defaults
from hil.harness import LockstepBusError, RunSpec, run_lockstep
from hil.scenario import load_scenario

SPEC = RunSpec("robust", None, None, "tubesteer")


def _short_run(bus: str | None):
    scenario = replace(load_scenario("check_step_1m_60kph"), duration_s=2.0)
    return run_lockstep(scenario, SPEC, None, setup=profile_defaults("tubesteer"), bus=bus)


def _fingerprint(data) -> tuple:
    return (data.frames_sent, data.frames_recorded,
            [c.command.angle_rad for c in data.cycles],
            [s.y_m for s in data.truth])


def test_a_named_virtual_bus_gives_the_same_run_as_the_runs_own() -> None:
    # the named bus does not preserve the senders' time stamps: the lockstep stamps them
    assert _fingerprint(_short_run(f"virtual:lockstep-{os.getpid()}")) == \
        _fingerprint(_short_run(None))


def test_another_sender_on_the_bus_is_refused() -> None:
    channel = f"lockstep-intruder-{os.getpid()}"
    stop = threading.Event()

    def babble() -> None:
        with can.Bus(interface="virtual", channel=channel) as bus:
            while not stop.wait(0.001):
                bus.send(can.Message(arbitration_id=0x7FF, data=b"\x00", is_extended_id=False))

    t = threading.Thread(target=babble, daemon=True)
    t.start()
    try:
        with pytest.raises(LockstepBusError, match="another sender"):
            _short_run(f"virtual:{channel}")
    finally:
        stop.set()
        t.join(5.0)


def _vcan0_missing() -> str | None:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (AttributeError, OSError) as exc:
        return f"this kernel has no SocketCAN ({exc})"
    if not Path("/sys/class/net/vcan0").exists():
        return "no vcan0 interface (modprobe vcan; ip link add dev vcan0 type vcan; up)"
    return None


def test_socketcan_vcan0_gives_the_same_run_as_the_virtual_bus() -> None:
    reason = _vcan0_missing()
    if reason is not None:
        if os.environ.get("TUBESTEER_REQUIRE_VCAN") == "1":
            pytest.fail(f"TUBESTEER_REQUIRE_VCAN=1 but {reason}")
        pytest.skip(reason)
    assert _fingerprint(_short_run("socketcan:vcan0")) == _fingerprint(_short_run(None))


def test_hil_run_takes_a_bus_for_its_lockstep_and_names_one_it_cannot_open(tmp_path,
                                                                          capsys) -> None:
    from hil.__main__ import main

    args = ["run", "--scenario", "check_step_1m_60kph", "--duration", "1"]
    assert main([*args, "--bus", f"virtual:cli-{os.getpid()}", "--out",
                 str(tmp_path / "a")]) == 0
    assert (tmp_path / "a" / "report.json").exists()
    capsys.readouterr()
    assert main([*args, "--bus", "socketcan:no-such-can9", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--bus 'socketcan:no-such-can9'" in err[0]
