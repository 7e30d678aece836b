"""A lockstep run through any bus: every frame through it and back before the step goes on,
stamped with the lockstep time, so the same seed gives the same run on any bus."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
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


@pytest.mark.socketcan
def test_socketcan_vcan0_gives_the_same_run_as_the_virtual_bus(vcan0: str) -> None:
    assert _fingerprint(_short_run(f"socketcan:{vcan0}")) == _fingerprint(_short_run(None))


@pytest.mark.socketcan
def test_a_lockstep_run_through_vcan0_is_what_candump_saw(vcan0: str, candump: str,
                                                           tmp_path: Path) -> None:
    """Every frame of a lockstep HIL run through the kernel, as can-utils' candump logged it
    from the interface: the same frames in the same order as the recording holds."""
    from hil.mcap_reader import iter_frames

    log = tmp_path / "candump.log"
    with log.open("w") as out:
        dump = subprocess.Popen([candump, "-L", vcan0], stdout=out, stderr=subprocess.PIPE)
        try:
            time.sleep(0.5)  # candump's socket bound before the first frame
            scenario = replace(load_scenario("check_step_1m_60kph"), duration_s=1.0)
            run_lockstep(scenario, SPEC, tmp_path / "run", setup=profile_defaults("tubesteer"),
                         bus=f"socketcan:{vcan0}")
            time.sleep(0.5)  # the last frames into candump's log
        finally:
            dump.send_signal(signal.SIGINT)
            dump.wait(timeout=30)
    dumped = []
    for line in log.read_text().splitlines():
        # (1703350000.123456) vcan0 123#DEADBEEF
        _, channel, frame = line.split()
        assert channel == vcan0
        can_id, _, data = frame.partition("#")
        dumped.append((int(can_id, 16), bytes.fromhex(data)))
    recorded = [(m.arbitration_id, bytes(m.data)) for m in iter_frames(tmp_path / "run" /
                                                                       "traffic.mcap")]
    assert len(recorded) > 200
    assert dumped == recorded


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
