"""A receiver's record of the freshness it took (dbc.secoc.AcceptedFreshness): after a restart
no frame it took before can be replayed to it, the sender it was hearing is taken again, and a
record it cannot write or read is refused without losing a frame limit."""

from __future__ import annotations

import copy
import logging
import os
import re
import subprocess
import sys
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

import dbc.secoc
from controller.law.path import ReferencePath
from controller.law.path_file import write_csv
from controller.node.core import ControllerCore
from controller.node.params import parse_params
from dbc.codec import Receiver, Rejected, RejectReason, Sender, load_database
from dbc.secoc import (
    FRESHNESS_MAX,
    AcceptedFreshness,
    SecOcReceiver,
    SecOcSender,
    key_id,
    write_key,
)
from plant_emulator.config import DriverParams, PlantConfig
from plant_emulator.node import PlantNode

DB = load_database()
KEY = bytes(range(16))
ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}
X = np.linspace(0.0, 200.0, 401)


def _commands(tx: Sender, first: int, count: int) -> list[can.Message]:
    frames = []
    for i in range(first, first + count):
        t = 0.02 * i
        frames += tx.sync_frames("SteeringCommand", timestamp=t)
        frames.append(tx.pack("SteeringCommand", {"SteerEnable": 1, "SteerAngleCmd": 0.01},
                              timestamp=t))
    return frames


def _reasons(rx: Receiver, frames: list[can.Message]) -> list[RejectReason | None]:
    """What ``rx`` made of each SteeringCommand among ``frames`` (None: taken)."""
    out = []
    for f in frames:
        r = rx.check(f)
        if f.arbitration_id == 0x80:
            out.append(r.reason if isinstance(r, Rejected) else None)
    return out


def _late(frames: list[can.Message], dt: float) -> list[can.Message]:
    out = []
    for f in frames:
        g = copy.copy(f)
        g.timestamp = f.timestamp + dt
        out.append(g)
    return out


def test_a_restarted_receiver_with_its_record_takes_no_frame_it_took_before(
        tmp_path: Path) -> None:
    tx = Sender(DB, authentication=SecOcSender(KEY))
    session = _commands(tx, 0, 300)  # more than a block of 256: a replay may reach back over it
    before = Receiver(DB, authentication=SecOcReceiver(KEY, AcceptedFreshness(tmp_path / "a")))
    assert _reasons(before, session) == [None] * 300
    # the receiver restarts; the recorded session is played to it again, syncs and all
    again = Receiver(DB, authentication=SecOcReceiver(KEY, AcceptedFreshness(tmp_path / "a")))
    replayed = _reasons(again, _late(session, 10.0))
    assert None not in replayed
    assert set(replayed) <= {RejectReason.REPLAYED, RejectReason.MAC_FAILED}
    # what the record closes: without it the same replay is taken from its first sync on
    forgetful = Receiver(DB, authentication=SecOcReceiver(KEY))
    assert _reasons(forgetful, _late(session, 10.0)).count(None) == 300
    # the sender carries on: taken again after fewer than `ahead` frames, without a sync
    # (frame 300 is not one that carries a sync: 300 % 25 == 0 does; start at 301)
    carried_on = _reasons(again, _commands(tx, 301, 40))
    first = carried_on.index(None)
    assert first < AcceptedFreshness(tmp_path / "a").ahead
    assert carried_on[first:] == [None] * (40 - first)


def test_the_bound_is_written_before_the_frame_past_it_and_once_every_ahead_frames(
        tmp_path: Path, monkeypatch) -> None:
    writes: list[str] = []
    real = dbc.secoc._write_synced

    def counting(path: Path, text: str) -> None:
        writes.append(text)
        real(path, text)

    monkeypatch.setattr(dbc.secoc, "_write_synced", counting)
    record = AcceptedFreshness(tmp_path / "a", ahead=16)
    secoc = SecOcReceiver(KEY, record)
    rx = Receiver(DB, authentication=secoc)
    tx = Sender(DB, authentication=SecOcSender(KEY))
    for f in _commands(tx, 0, 100):
        rx.check(f)
        latest = secoc.latest("SteeringCommand")
        if latest is not None and latest >= 0:
            # on disk, every value taken is below the bound
            assert record.held(key_id(KEY))["SteeringCommand"] > latest
    # once when the receiver opens it (its key), then values 0, 16, ..., 96 each moved the
    # bound: ceil(100 / 16)
    assert len(writes) == 8
    assert writes[0] == ""  # nothing to hold yet
    assert writes[-1] == f"{key_id(KEY)} SteeringCommand 112\n"


def test_a_record_that_cannot_be_written_refuses_every_frame_and_nothing_raises(
        tmp_path: Path, caplog) -> None:
    state = tmp_path / "state"
    state.mkdir()
    secoc = SecOcReceiver(KEY, AcceptedFreshness(state / "a", ahead=16))
    rx = Receiver(DB, authentication=secoc)
    tx = Sender(DB, authentication=SecOcSender(KEY))
    assert _reasons(rx, _commands(tx, 0, 10)) == [None] * 10
    for f in state.iterdir():
        f.unlink()
    state.rmdir()  # the bound at 16 cannot be moved on any more
    with caplog.at_level(logging.ERROR, logger="dbc.secoc"):
        reasons = _reasons(rx, _commands(tx, 10, 20))
    assert reasons[:6] == [None] * 6  # 10..15 are below the bound on record
    assert reasons[6:] == [RejectReason.NOT_RECORDED] * 14
    assert secoc.failure is not None and "record" in secoc.failure
    assert len([r for r in caplog.records if "refused from now on" in r.message]) == 1


def test_a_record_spoilt_while_the_node_runs_refuses_every_frame_and_nothing_raises(
        tmp_path: Path) -> None:
    secoc = SecOcReceiver(KEY, AcceptedFreshness(tmp_path / "a", ahead=16))
    rx = Receiver(DB, authentication=secoc)
    tx = Sender(DB, authentication=SecOcSender(KEY))
    assert _reasons(rx, _commands(tx, 0, 10)) == [None] * 10
    (tmp_path / "a").write_text("not a record\n")  # another hand wrote it
    reasons = _reasons(rx, _commands(tx, 10, 10))
    assert reasons[:6] == [None] * 6 and reasons[6:] == [RejectReason.NOT_RECORDED] * 4
    assert secoc.failure is not None and "line 1" in secoc.failure


def test_a_record_that_cannot_be_written_is_refused_when_the_receiver_starts(
        tmp_path: Path) -> None:
    with pytest.raises(OSError):
        SecOcReceiver(KEY, AcceptedFreshness(tmp_path / "no such directory" / "accepted"))


def test_each_key_keeps_its_own_bounds(tmp_path: Path) -> None:
    """A new key's sender (starting at 0) is taken; a start with a wrong key takes nothing of
    the right key's record away, so a replay after the key is back is still refused."""
    tx = Sender(DB, authentication=SecOcSender(KEY))
    session = _commands(tx, 0, 300)
    first = Receiver(DB, authentication=SecOcReceiver(KEY, AcceptedFreshness(tmp_path / "a")))
    assert _reasons(first, session) == [None] * 300
    other = bytes(range(16, 32))
    with_other = Receiver(DB, authentication=SecOcReceiver(other,
                                                           AcceptedFreshness(tmp_path / "a")))
    reasons = _reasons(with_other, _commands(Sender(DB, authentication=SecOcSender(other)), 0,
                                             30))
    assert reasons == [None] * 30
    back = Receiver(DB, authentication=SecOcReceiver(KEY, AcceptedFreshness(tmp_path / "a")))
    assert None not in _reasons(back, _late(session, 20.0))
    lines = sorted((tmp_path / "a").read_text().splitlines())
    assert [line.split()[0] for line in lines] == sorted([key_id(KEY), key_id(other)])


def test_receivers_sharing_a_file_keep_each_other_s_bounds(tmp_path: Path) -> None:
    eps = SecOcReceiver(KEY, AcceptedFreshness(tmp_path / "a"))
    controller = SecOcReceiver(KEY, AcceptedFreshness(tmp_path / "a"))
    Receiver(DB, authentication=eps)
    rx_eps = Receiver(DB, authentication=eps)
    _reasons(rx_eps, _commands(Sender(DB, authentication=SecOcSender(KEY)), 0, 40))
    controller.record.advance("DriverRequest", 5)  # type: ignore[union-attr]
    assert AcceptedFreshness(tmp_path / "a").held(key_id(KEY)) == {"SteeringCommand": 48,
                                                                   "DriverRequest": 21}


def test_a_restarted_receiver_takes_the_frame_at_its_bound_and_none_below(
        tmp_path: Path) -> None:
    tx = Sender(DB, authentication=SecOcSender(KEY))
    frames = _commands(tx, 0, 40)  # values 0..39: the bound on record is 48
    before = Receiver(DB, authentication=SecOcReceiver(KEY, AcceptedFreshness(tmp_path / "a")))
    assert _reasons(before, frames) == [None] * 40
    _commands(tx, 40, 7)  # 40..46 sent while the receiver is down, and lost
    restarted = Receiver(DB, authentication=SecOcReceiver(KEY,
                                                          AcceptedFreshness(tmp_path / "a")))
    assert _reasons(restarted, _commands(tx, 47, 2)) == [RejectReason.REPLAYED, None]


def test_the_bound_of_a_used_up_key_is_its_last_value_and_one(tmp_path: Path) -> None:
    record = AcceptedFreshness(tmp_path / "a")
    record.open_for(key_id(KEY))
    record.advance("SteeringCommand", FRESHNESS_MAX - 3)
    assert record.bounds["SteeringCommand"] == FRESHNESS_MAX + 1
    assert AcceptedFreshness(tmp_path / "a") is not None  # reads back: MAX + 1 is a bound
    (tmp_path / "b").write_text(f"{key_id(KEY)} SteeringCommand {FRESHNESS_MAX + 2}\n")
    with pytest.raises(ValueError, match="line 1"):
        AcceptedFreshness(tmp_path / "b")
    with pytest.raises(ValueError, match="before open_for"):
        AcceptedFreshness(tmp_path / "c").advance("SteeringCommand", 1)


@pytest.mark.parametrize("body", ["SteeringCommand\n", "SteeringCommand -3\n",
                                  "SteeringCommand 12 13\n", "SteeringCommand 99999999999\n",
                                  "SteeringCommand 5\nKEY SteeringCommand 6\n", "\x00\x01\n",
                                  "1-bad SteeringCommand 5\n", None])
def test_a_record_file_that_holds_no_record_is_refused_naming_file_and_line(
        tmp_path: Path, body: str | None) -> None:
    # after a good line, a line with the key id (KEY: the same key and name again), or (None)
    # a line without its key id
    good = f"{key_id(KEY)} DriverRequest 16\n"
    text = "SteeringCommand 16\n" if body is None else good + body.replace(
        "KEY", key_id(KEY)).replace("SteeringCommand 5\n", f"{key_id(KEY)} SteeringCommand 5\n")
    (tmp_path / "a").write_text(text)
    with pytest.raises(ValueError, match=re.escape(f"{tmp_path / 'a'}, line ")):
        AcceptedFreshness(tmp_path / "a")


def test_the_controller_restarted_with_its_record_takes_no_replay_of_the_driver_s_requests(
        tmp_path: Path) -> None:
    """The threat it closes: the car's requests of the last seconds, an engage press among
    them, played again to a controller that has just restarted."""
    write_key(tmp_path / "k", KEY)
    setup = parse_params(f'[secoc]\nkey_file = "{tmp_path / "k"}"\n'
                         f'accepted_file = "{tmp_path / "accepted"}"\n')
    car = PlantNode(PlantConfig(driver=DriverParams(engage_at_s=0.0)), DB, key=KEY)
    session = car.advance(2.0)
    path = ReferencePath.from_points(X, np.zeros_like(X))

    def controller() -> ControllerCore:
        return ControllerCore(path, setup, authentication=SecOcSender(KEY),
                              accepted=AcceptedFreshness(setup.secoc.accepted_file))

    before = controller()
    for f in session:
        before.on_frame(f, f.timestamp)
    assert before.monitor.last_accepted_s.get("DriverRequest") is not None
    restarted = controller()
    for f in session:  # as they were sent, from the first sync and the engage press on
        restarted.on_frame(f, f.timestamp)
    assert restarted.monitor.last_accepted_s.get("DriverRequest") is None
    assert restarted.monitor.rejected.get("replayed", 0) > 0
    # the car carries on: its requests are taken again within ahead (16) frames of 50 ms
    first_taken = None
    for f in car.advance(3.0):
        restarted.on_frame(f, f.timestamp)
        if first_taken is None:
            first_taken = restarted.monitor.last_accepted_s.get("DriverRequest")
    assert first_taken is not None and first_taken < 2.0 + 16 * 0.05


def test_the_eps_restarted_with_its_record_follows_no_replayed_command(tmp_path: Path) -> None:
    config = PlantConfig(driver=DriverParams(engage_at_s=0.0))
    tx = Sender(DB, authentication=SecOcSender(KEY))
    commands = _commands(tx, 0, 50)
    eps = PlantNode(config, DB, key=KEY, accepted=AcceptedFreshness(tmp_path / "eps"))
    eps.advance(0.2)
    taken = [eps.on_frame(f, 0.2 + 0.02 * k).outcome for k, f in enumerate(commands)]
    assert taken.count("accepted") > 0
    again = PlantNode(config, DB, key=KEY, accepted=AcceptedFreshness(tmp_path / "eps"))
    again.advance(0.2)
    verdicts = [again.on_frame(f, 0.2 + 0.02 * k) for k, f in enumerate(commands)]
    assert not any(v.outcome == "accepted" for v in verdicts)
    assert {v.reason for v in verdicts if v.outcome == "rejected"} <= {"REPLAYED", "MAC_FAILED"}


def test_an_accepted_file_needs_a_key_file_and_a_file_of_its_own() -> None:
    with pytest.raises(ValueError, match=r"accepted_file without secoc\.key_file"):
        parse_params('[secoc]\naccepted_file = "/tmp/x"\n')
    with pytest.raises(ValueError, match=r"must not be secoc\.freshness_file"):
        parse_params('[secoc]\nkey_file = "/k"\nfreshness_file = "/tmp/x"\n'
                     'accepted_file = "/tmp/x"\n')


@pytest.mark.parametrize("case", ["holds_no_record", "cannot_be_written"])
def test_controller_run_refuses_an_accepted_file_it_cannot_use(tmp_path: Path,
                                                               case: str) -> None:
    write_key(tmp_path / "k", KEY)
    accepted = tmp_path / "accepted"
    if case == "holds_no_record":
        accepted.write_text(f"{key_id(KEY)} SteeringCommand 16\n"
                            f"{key_id(KEY)} DriverRequest twelve\n")
    else:
        accepted = tmp_path / "no such directory" / "accepted"
    cfg = tmp_path / "car.toml"
    cfg.write_text(f'[secoc]\nkey_file = "{tmp_path / "k"}"\n'
                   f'accepted_file = "{accepted}"\n')
    write_csv(ReferencePath.from_points(X, np.zeros_like(X)), tmp_path / "path.csv")
    r = subprocess.run([sys.executable, "-m", "controller", "run", "--path",
                        str(tmp_path / "path.csv"), "--config", str(cfg), "--speeds", "20",
                        "--duration", "0.2", "--bus", f"virtual:{uuid.uuid4().hex}"], env=ENV,
                       capture_output=True, text=True, timeout=100)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert str(accepted) in r.stderr and "Traceback" not in r.stderr
    assert ("line 2" if case == "holds_no_record" else "cannot be written") in r.stderr


@pytest.mark.parametrize("case", ["no_key", "bad_record", "bad_freshness", "unwritable",
                                  "same_file"])
def test_plant_emulator_run_refuses_a_freshness_or_accepted_file_it_cannot_use(
        tmp_path: Path, case: str, capsys) -> None:
    from plant_emulator.__main__ import main

    scenario = tmp_path / "s.toml"
    scenario.write_text("[initial]\nspeed_kmh = 50.0\n")
    write_key(tmp_path / "k", KEY)
    (tmp_path / "bad").write_text("not a count\n")
    args = {"no_key": ["--accepted-file", str(tmp_path / "a")],
            "bad_record": ["--key-file", str(tmp_path / "k"), "--accepted-file",
                           str(tmp_path / "bad")],
            "bad_freshness": ["--key-file", str(tmp_path / "k"), "--freshness-file",
                              str(tmp_path / "bad")],
            "unwritable": ["--key-file", str(tmp_path / "k"), "--accepted-file",
                           str(tmp_path / "no such directory" / "a")],
            "same_file": ["--key-file", str(tmp_path / "k"), "--accepted-file",
                          str(tmp_path / "f"), "--freshness-file", str(tmp_path / "f")]}[case]
    assert main(["run", "--scenario", str(scenario), "--duration", "0.1", *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(("--accepted-file", "--freshness-file")), err


def test_the_car_restarted_with_its_freshness_file_is_taken_by_a_controller_with_a_record(
        tmp_path: Path) -> None:
    """Both records at once, as the real-time harness runs them: the car restarts and goes on
    from its reserved freshness, which the controller's record does not hold against it."""
    from dbc.secoc import FreshnessReservation

    write_key(tmp_path / "k", KEY)
    setup = parse_params(f'[secoc]\nkey_file = "{tmp_path / "k"}"\n'
                         f'accepted_file = "{tmp_path / "accepted"}"\n')
    core = ControllerCore(ReferencePath.from_points(X, np.zeros_like(X)), setup,
                          authentication=SecOcSender(KEY),
                          accepted=AcceptedFreshness(tmp_path / "accepted"))
    config = PlantConfig(driver=DriverParams(engage_at_s=0.0))
    for f in PlantNode(config, DB, key=KEY,
                       freshness=FreshnessReservation(tmp_path / "car")).advance(1.0):
        core.on_frame(f, f.timestamp)
    first = core.monitor.last_accepted_s.get("DriverRequest")
    restarted = PlantNode(config, DB, key=KEY, freshness=FreshnessReservation(tmp_path / "car"))
    for f in _late(restarted.advance(1.0), 1.5):
        core.on_frame(f, f.timestamp)
    assert first is not None and core.monitor.last_accepted_s["DriverRequest"] > 2.0
    assert "replayed" not in core.monitor.rejected and "mac_failed" not in core.monitor.rejected
