"""Authenticated steering (dbc.secoc): the MAC, the freshness, the key file, and the EPS and the
controller that use them."""

from __future__ import annotations

import copy
import os
import stat
import subprocess
import sys
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.law.path import ReferencePath
from controller.law.path_file import write_csv
from controller.node.authentication import SecOcParams, command_authentication
from controller.node.core import ControllerCore
from controller.node.params import dump_params, parse_params, profile_defaults
from dbc.codec import Decoded, Receiver, Rejected, RejectReason, Sender, load_database
from dbc.e2e import e2e_p01_crc
from dbc.secoc import (
    FRESHNESS_MAX,
    REPLAY_LOOKBACK_BLOCKS,
    Authenticator,
    FreshnessReservation,
    KeyFileError,
    SecOcReceiver,
    SecOcSender,
    read_key,
    write_key,
)
from plant_emulator.config import DriverParams, PlantConfig, SensorParams
from plant_emulator.node import PlantNode

DB = load_database()
KEY = bytes(range(16))
ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}


def _command(tx: Sender, t: float, angle: float = 0.01, enable: int = 1) -> list[can.Message]:
    frames = tx.sync_frames("SteeringCommand", timestamp=t)
    frames.append(tx.pack("SteeringCommand", {"SteerEnable": enable, "SteerAngleCmd": angle},
                          timestamp=t))
    return frames


def _pair(key: bytes = KEY) -> tuple[Sender, Receiver]:
    return (Sender(DB, authentication=SecOcSender(key)),
            Receiver(DB, authentication=SecOcReceiver(key)))


def _at(msg: can.Message, t: float) -> can.Message:
    out = copy.copy(msg)
    out.timestamp = t
    return out


def _reason(result: Decoded | Rejected) -> RejectReason | None:
    return result.reason if isinstance(result, Rejected) else None


# ---- the MAC ---------------------------------------------------------------------------------
def test_the_mac_is_aes_cmac_truncated_to_its_24_high_bits() -> None:
    """RFC 4493, example 2: the 16-byte message 6bc1bee2 2e409f96 e93d7e11 7393172a under the
    key 2b7e1516 28aed2a6 abf71588 09cf4f3c has the CMAC 070a16b4 6b4d4144 f79bdd9d d04a287c;
    laid out as data ID, authentic bytes and freshness it is the same message."""
    key = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
    mac = Authenticator(key).mac(0x6BC1, bytes.fromhex("bee22e409f96e93d7e11"), 0x7393172A)
    assert mac == 0x070A16


def test_every_frame_of_a_long_run_is_accepted_across_the_low_byte_wrap() -> None:
    tx, rx = _pair()
    for i in range(1000):
        for f in _command(tx, 0.02 * i):
            assert isinstance(rx.check(f), Decoded), i
    assert rx.authentication is not None
    assert rx.authentication.latest("SteeringCommand") == 999


def test_a_sync_goes_before_the_first_frame_and_every_25() -> None:
    tx, _ = _pair()
    syncs = [i for i in range(100)
             if len(_command(tx, 0.02 * i)) == 2]
    assert DB.sync_every("SteeringCommand") == 25 and syncs == [0, 25, 50, 75]
    # every 0.5 s whatever the message's own cycle: DriverRequest's is 50 ms
    assert DB.sync_every("DriverRequest") == 10 and DB.sync_every("PoseHeading") == 1


def test_a_forged_or_altered_frame_is_refused_and_costs_the_sender_nothing() -> None:
    """A frame without the key, or one whose angle was changed and its CRC recomputed, fails
    the MAC; it is refused before the counter is looked at, so a forged frame with a jumped
    counter no longer costs the next genuine frame (2,789 of 14,000 did with E2E alone)."""
    tx, rx = _pair()
    for i in range(10):
        for f in _command(tx, 0.02 * i):
            rx.check(f)
    forger = Sender(DB)  # no key: MAC zero
    for _ in range(8):  # its counter jumps 7 past the controller's
        forged = forger.pack("SteeringCommand", {"SteerEnable": 1, "SteerAngleCmd": 0.2},
                             timestamp=0.195)
    assert _reason(rx.check(forged)) is RejectReason.MAC_FAILED
    genuine = _command(tx, 0.2)[-1]
    altered = DB.encode("SteeringCommand", {"SteerEnable": 1, "SteerAngleCmd": 0.3},
                        int(genuine.data[1] & 0x0F))
    data = bytearray(altered)
    data[4:8] = genuine.data[4:8]  # the genuine freshness and MAC on another angle
    data[0] = e2e_p01_crc(DB.spec("SteeringCommand").data_id, bytes(data[1:]))
    tampered = can.Message(arbitration_id=0x80, data=bytes(data), is_extended_id=False,
                           timestamp=0.2)
    assert _reason(rx.check(tampered)) is RejectReason.MAC_FAILED
    assert isinstance(rx.check(genuine), Decoded)


@pytest.mark.parametrize("age_frames", [1, 3, 100, 256 * REPLAY_LOOKBACK_BLOCKS - 1])
def test_a_replayed_frame_is_refused_as_a_replay(age_frames: int) -> None:
    """Including the last frame again after 10 cycle times of silence, which E2E's resync rule
    alone accepts, and an old frame whose counter happens to fit."""
    tx, rx = _pair()
    sent = []
    for i in range(age_frames + 1):
        for f in _command(tx, 0.02 * i):
            assert isinstance(rx.check(f), Decoded)
            if f.arbitration_id == 0x80:
                sent.append(f)
    old = sent[-age_frames] if age_frames > 1 else sent[-1]
    later = 0.02 * (age_frames + 1) + 0.3  # past E2E's resync silence
    assert _reason(rx.check(_at(old, later))) is RejectReason.REPLAYED


def test_a_receiver_that_joins_late_or_lost_track_is_synchronised_by_the_next_sync() -> None:
    tx, _ = _pair()
    rx = Receiver(DB, authentication=SecOcReceiver(KEY))
    results = []
    for i in range(30):
        frames = _command(tx, 0.02 * i)
        if i >= 3:
            results += [rx.check(f) for f in frames]
    reasons = [_reason(r) for r in results]
    # refused until the sync before frame 25, then every frame
    assert reasons[:22] == [RejectReason.NOT_SYNCHRONIZED] * 22
    assert reasons[22:] == [None] * (len(reasons) - 22)
    # 300 frames lost (more than the low byte tells): refused until the next sync
    for i in range(30, 330):
        _command(tx, 0.02 * i)
    after = [_reason(rx.check(f)) for i in range(330, 360) for f in _command(tx, 0.02 * i)]
    assert RejectReason.MAC_FAILED in after[:5] and after[-5:] == [None] * 5


def test_a_replayed_sync_cannot_take_the_freshness_back() -> None:
    tx, rx = _pair()
    frames = [f for i in range(300) for f in _command(tx, 0.02 * i)]
    for f in frames:
        rx.check(f)
    first_sync, first_command = frames[0], frames[1]
    assert first_sync.arbitration_id == 0x81
    assert isinstance(rx.check(_at(first_sync, 7.0)), Decoded)  # and nothing changes
    assert rx.authentication is not None
    assert rx.authentication.latest("SteeringCommand") == 299
    assert _reason(rx.check(_at(first_command, 7.01))) is RejectReason.REPLAYED
    assert all(isinstance(rx.check(f), Decoded)
               for i in range(350, 360) for f in _command(tx, 0.02 * i)
               if f.arbitration_id == 0x80)


def test_a_restart_continues_from_the_reserved_freshness(tmp_path: Path) -> None:
    store = FreshnessReservation(tmp_path / "freshness", block=64)
    rx = Receiver(DB, authentication=SecOcReceiver(KEY))
    before = Sender(DB, authentication=SecOcSender(KEY, store))
    for i in range(100):  # two blocks and more
        for f in _command(before, 0.02 * i):
            assert isinstance(rx.check(f), Decoded)
    assert stat.S_IMODE((tmp_path / "freshness").stat().st_mode) == 0o600
    again = Sender(DB, authentication=SecOcSender(KEY, store))  # the process restarted
    # the command's first frame is refused by E2E (its alive counter started again), then
    # every frame is taken
    results = [rx.check(f) for i in range(100, 110) for f in _command(again, 0.02 * i)]
    assert [_reason(r) for r in results[:3]] == [None, RejectReason.COUNTER_JUMPED, None]
    assert all(isinstance(r, Decoded) for r in results[2:])
    # a restart without the file starts at 0 again: the receiver refuses it
    forgetful = Sender(DB, authentication=SecOcSender(KEY))
    refused = [rx.check(f) for i in range(110, 140) for f in _command(forgetful, 0.02 * i)]
    assert not any(isinstance(r, Decoded) and r.name == "SteeringCommand" for r in refused)


def test_a_freshness_file_that_holds_no_count_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "freshness"
    f.write_text("twelve\n")
    with pytest.raises(ValueError, match="freshness file"):
        FreshnessReservation(f).reserve()


def test_an_exhausted_key_stops_at_its_last_value_and_is_refused() -> None:
    tx = SecOcSender(KEY, first_freshness=FRESHNESS_MAX - 1)
    assert [tx.take("SteeringCommand") for _ in range(3)] == [FRESHNESS_MAX - 1, FRESHNESS_MAX,
                                                               FRESHNESS_MAX]


# ---- the key file ----------------------------------------------------------------------------
def test_a_key_file_is_written_for_its_owner_alone_and_read_back(tmp_path: Path) -> None:
    key = write_key(tmp_path / "k")
    assert stat.S_IMODE((tmp_path / "k").stat().st_mode) == 0o600
    assert read_key(tmp_path / "k") == key and len(key) == 16
    with pytest.raises(FileExistsError):
        write_key(tmp_path / "k")


@pytest.mark.parametrize(("mode", "text", "message"), [
    (0o644, "00" * 16, "too open"),
    (0o640, "00" * 16, "too open"),
    (0o602, "00" * 16, "too open"),
    (0o600, "00" * 15, "32 hex digits"),
    (0o600, "zz" * 16, "32 hex digits"),
    (0o600, "00" * 16 + "00", "32 hex digits"),
])
def test_a_key_file_others_can_read_or_that_holds_no_key_is_refused(tmp_path: Path, mode: int,
                                                                     text: str,
                                                                     message: str) -> None:
    f = tmp_path / "k"
    f.write_text(text + "\n")
    f.chmod(mode)
    with pytest.raises(KeyFileError, match=message) as err:
        read_key(f)
    assert str(f) in str(err.value)


def test_a_missing_key_file_is_refused_naming_it(tmp_path: Path) -> None:
    with pytest.raises(KeyFileError, match="nope"):
        read_key(tmp_path / "nope")
    with pytest.raises(KeyFileError, match="regular file"):
        read_key(tmp_path)


# ---- the EPS and the controller --------------------------------------------------------------
def test_the_eps_with_a_key_follows_the_authenticated_commands_alone() -> None:
    quiet = SensorParams(steer_angle_noise_rad=0.0, steer_rate_noise_radps=0.0)
    plant = PlantNode(PlantConfig(sensors=quiet, driver=DriverParams(engage_at_s=0.0)), DB,
                      key=KEY)
    ctrl_tx = Sender(DB, authentication=SecOcSender(KEY))
    forger = Sender(DB, channel="intruder")
    verdicts = []
    for i in range(5):
        t = 0.1 + 0.02 * i
        plant.advance(t)
        for f in _command(ctrl_tx, t, angle=0.002 * i):
            verdicts.append(plant.on_frame(f, t).outcome)
        forged = forger.pack("SteeringCommand", {"SteerEnable": 1, "SteerAngleCmd": 0.002 * i},
                             timestamp=t)
        verdicts.append(plant.on_frame(forged, t).outcome)
    assert verdicts[:2] == ["synchronized", "accepted"]
    assert verdicts.count("accepted") == 5 and verdicts.count("rejected") == 5
    # counted, but not as the controller's refused commands (CmdRejectCount, ActuatorFault)
    assert plant.rejections() == {"MAC_FAILED": 5} and plant.reject_count == 0
    assert plant.fault.name == "NONE"


def test_an_eps_without_a_key_ignores_the_syncs() -> None:
    plant = PlantNode(PlantConfig(), DB)
    sync = _command(Sender(DB, authentication=SecOcSender(KEY)), 0.0)[0]
    assert sync.arbitration_id == 0x81
    assert plant.on_frame(sync, 0.0).outcome == "ignored"


def test_the_controller_signs_its_commands_with_the_key_of_its_config(tmp_path: Path) -> None:
    write_key(tmp_path / "k", KEY)
    params = SecOcParams(key_file=str(tmp_path / "k"), freshness_file=str(tmp_path / "f"))
    setup = parse_params(f'[secoc]\nkey_file = "{params.key_file}"\n'
                         f'freshness_file = "{params.freshness_file}"\n')
    assert setup.secoc == params and parse_params(dump_params(setup)) == setup
    x = np.linspace(0.0, 200.0, 401)
    core = ControllerCore(ReferencePath.from_points(x, np.zeros_like(x)), setup,
                          authentication=command_authentication(setup.secoc))
    rx = Receiver(DB, authentication=SecOcReceiver(KEY))
    frames = core.step(0.0)
    assert [f.arbitration_id for f in frames] == [0x81, 0x80]
    assert all(isinstance(rx.check(f), Decoded) for f in frames)
    assert (tmp_path / "f").exists()  # the first block reserved before the bus opens


def test_a_freshness_file_needs_a_key_file() -> None:
    with pytest.raises(ValueError, match="key_file"):
        SecOcParams(freshness_file="/tmp/x")
    assert profile_defaults().secoc == SecOcParams()


def test_controller_run_refuses_a_key_file_others_can_read(tmp_path: Path) -> None:
    key = tmp_path / "k"
    write_key(key)
    key.chmod(0o644)
    cfg = tmp_path / "car.toml"
    cfg.write_text(f'[secoc]\nkey_file = "{key}"\n')
    x = np.linspace(0.0, 300.0, 601)
    path = tmp_path / "path.csv"
    write_csv(ReferencePath.from_points(x, np.zeros_like(x)), path)
    r = subprocess.run([sys.executable, "-m", "controller", "run", "--path", str(path),
                        "--config", str(cfg), "--speeds", "20", "--duration", "0.2",
                        "--bus", f"virtual:{uuid.uuid4().hex}"], env=ENV,
                       capture_output=True, text=True, timeout=100)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "too open" in r.stderr and str(key) in r.stderr and "Traceback" not in r.stderr


def test_plant_emulator_run_refuses_a_bad_key_file(tmp_path: Path) -> None:
    from plant_emulator.__main__ import main

    scenario = tmp_path / "s.toml"
    scenario.write_text("[initial]\nspeed_kmh = 50.0\n")
    assert main(["run", "--scenario", str(scenario), "--key-file",
                 str(tmp_path / "missing"), "--duration", "0.1"]) == 2


# ---- hostile frames --------------------------------------------------------------------------
HOSTILE = st.lists(st.tuples(st.sampled_from(("flip", "replay", "random", "sync_flip")),
                             st.integers(0, 2**31)), min_size=1, max_size=4)


@settings(derandomize=True, database=None, deadline=None, max_examples=150)
@given(st.lists(HOSTILE, min_size=20, max_size=60))
def test_no_hostile_frame_is_taken_and_every_genuine_one_is(between: list) -> None:
    """Between genuine commands and syncs: a genuine frame with one bit of bytes 1..7 flipped
    and the CRC made good again, replays of any earlier frame (commands and syncs), random
    frames with a good CRC. The EPS's receiver takes every genuine frame and no other."""
    tx, rx = _pair()
    spec = DB.spec("SteeringCommand")
    sent: list[can.Message] = []
    t = 0.0
    for i, hostile in enumerate(between):
        t = 0.02 * i
        for f in _command(tx, t, angle=1e-4 * (i % 40)):
            assert isinstance(rx.check(f), Decoded), i
            sent.append(f)
        for kind, n in hostile:
            t += 1e-4
            base = sent[n % len(sent)]
            data = bytearray(base.data)
            if kind in ("flip", "sync_flip"):
                source = sent[-1] if kind == "flip" else next(
                    f for f in reversed(sent) if f.arbitration_id == 0x81)
                data = bytearray(source.data)
                bit = 8 + n % 56
                data[bit // 8] ^= 1 << (bit % 8)
                base = source
            elif kind == "random":
                data = bytearray(np.random.default_rng(n).integers(0, 256, 8, dtype=np.uint8))
                data[1] = (data[1] & 0xF0) | ((int(sent[-1].data[1]) + 1) & 0x0F)
            if kind != "replay":
                data_id = DB.spec_by_id(base.arbitration_id).data_id  # type: ignore[union-attr]
                data[0] = e2e_p01_crc(data_id, bytes(data[1:]))
            msg = can.Message(arbitration_id=base.arbitration_id if kind != "random"
                              else spec.frame_id, data=bytes(data), is_extended_id=False,
                              timestamp=t)
            result = rx.check(msg)
            if isinstance(result, Decoded):
                # only a sync telling nothing new passes (a replayed or altered-to-older one)
                assert result.name == "SteeringCommandFreshness", (kind, n)
                assert rx.authentication is not None
                assert rx.authentication.latest("SteeringCommand") == sum(
                    f.arbitration_id == 0x80 for f in sent) - 1


def test_a_replay_older_than_the_look_back_is_a_mac_failure() -> None:
    tx, rx = _pair()
    sent = [f for i in range(256 * REPLAY_LOOKBACK_BLOCKS + 10)
            for f in _command(tx, 0.02 * i) if isinstance(rx.check(f), Decoded)]
    commands = [f for f in sent if f.arbitration_id == 0x80]
    assert _reason(rx.check(_at(commands[5], 100.0))) is RejectReason.MAC_FAILED
    assert _reason(rx.check(_at(commands[20], 100.1))) is RejectReason.REPLAYED


def test_the_file_is_ahead_of_every_value_used_and_written_once_a_block(tmp_path: Path) -> None:
    """Each value is reserved before it is used (a crash after any frame restarts past it),
    and a block is reserved once, not per frame."""
    path = tmp_path / "freshness"
    tx = SecOcSender(KEY, FreshnessReservation(path, block=64))
    for _ in range(100):
        used = tx.take("SteeringCommand")
        assert int(path.read_text()) > used
    assert int(path.read_text()) == 128


def test_two_senders_of_one_file_never_share_a_value(tmp_path: Path) -> None:
    """A second process on the same file (a restart while the old one still runs) takes the
    next block; the first, at the end of its own, continues after the second's."""
    store = FreshnessReservation(tmp_path / "freshness", block=64)
    first, second = SecOcSender(KEY, store), SecOcSender(KEY, store)
    a = [first.take("SteeringCommand") for _ in range(60)]
    b = [second.take("SteeringCommand") for _ in range(10)]
    a += [first.take("SteeringCommand") for _ in range(10)]
    assert b[0] == 64 and a[-1] == 133 and not set(a) & set(b)


def test_the_last_freshness_of_a_key_is_taken_once() -> None:
    tx = Sender(DB, authentication=SecOcSender(KEY, first_freshness=FRESHNESS_MAX - 2))
    rx = Receiver(DB, authentication=SecOcReceiver(KEY))
    results = [rx.check(f) for i in range(4) for f in _command(tx, 0.02 * i)]
    commands = [r for r in results if isinstance(r, Rejected) or r.name == "SteeringCommand"]
    assert [_reason(r) for r in commands] == [None, None, None, RejectReason.REPLAYED]


def test_a_sync_takes_the_receiver_to_its_block_and_not_before() -> None:
    """The sync before freshness 275 says block 256: a receiver that takes it refuses a frame
    of 255 sent before it (the end of the block before)."""
    tx = Sender(DB, authentication=SecOcSender(KEY, first_freshness=250))
    frames = [f for i in range(30) for f in _command(tx, 0.02 * i)]
    syncs = [f for f in frames if f.arbitration_id == 0x81]
    assert [int.from_bytes(f.data[2:5], "little") for f in syncs] == [0, 1]
    rx = Receiver(DB, authentication=SecOcReceiver(KEY))
    assert isinstance(rx.check(syncs[1]), Decoded)
    before = [f for f in frames if f.arbitration_id == 0x80][5]  # freshness 255
    assert before.data[4] == 255
    assert _reason(rx.check(_at(before, 1.0))) is not None


@pytest.mark.parametrize(("old", "new", "words"), [
    (" SG_ SecOC_MAC : 40|24@1+ (1,0) [0|16777215] \"\" Plant\n\nBO_ 129",
     " SG_ SecOC_MAC : 40|24@1- (1,0) [-8388608|8388607] \"\" Plant\n\nBO_ 129",
     ["SteeringCommand", "SecOC_MAC", "unsigned"]),
    (" SG_ SecOC_Freshness : 32|8@1+ (1,0) [0|255] \"\" Plant",
     " SG_ SecOC_Freshness : 32|7@1+ (1,0) [0|127] \"\" Plant",
     ["SecOC_Freshness", "8 bits"]),
    ('BA_ "SecOCFreshnessOf" BO_ 129 128;', 'BA_ "SecOCFreshnessOf" BO_ 129 256;',
     ["SteeringCommandFreshness", "256", "not a secured message"]),
    # a secured message with one of its two fields, either one
    (' SG_ SecOC_MAC : 40|24@1+ (1,0) [0|16777215] "" Plant\n\nBO_ 129', '\nBO_ 129',
     ["SteeringCommand", "needs the signals SecOC_Freshness and SecOC_MAC"]),
    (' SG_ SecOC_Freshness : 32|8@1+ (1,0) [0|255] "" Plant\n', '',
     ["SteeringCommand", "needs the signals SecOC_Freshness and SecOC_MAC"]),
    # a sync without the freshness it carries
    (' SG_ SecOC_FreshnessHigh : 16|24@1+ (1,0) [0|16777215] "" Plant\n', '',
     ["SteeringCommandFreshness", "a sync needs the signals"]),
])
def test_a_dbc_whose_secoc_fields_the_codec_cannot_use_is_refused(tmp_path: Path, old: str,
                                                                  new: str,
                                                                  words: list[str]) -> None:
    text = (ROOT / "dbc" / "vehicle.dbc").read_text()
    assert text.count(old) == 1
    bad = tmp_path / "bad.dbc"
    bad.write_text(text.replace(old, new))
    with pytest.raises(ValueError) as err:
        load_database(bad)
    for word in words:
        assert word in str(err.value)


def test_a_restarted_sender_sends_a_sync_before_its_first_command(tmp_path: Path) -> None:
    """Wherever its reserved freshness starts (65536 after one block: not a multiple of 25)."""
    store = FreshnessReservation(tmp_path / "freshness")
    for start in (0, 1 << 16):
        sender = SecOcSender(KEY, store)
        assert sender.peek("SteeringCommand") == start  # reserved at start, as the node does
        frames = _command(Sender(DB, authentication=sender), 0.0)
        assert [f.arbitration_id for f in frames] == [0x81, 0x80]


def test_a_block_that_cannot_be_reserved_faults_the_node_and_nothing_raises(
        tmp_path: Path) -> None:
    state = tmp_path / "state"
    state.mkdir()
    write_key(tmp_path / "k", KEY)
    setup = parse_params(f'[secoc]\nkey_file = "{tmp_path / "k"}"\n'
                         f'freshness_file = "{state / "freshness"}"\n')
    auth = SecOcSender(KEY, FreshnessReservation(state / "freshness", block=4))
    x = np.linspace(0.0, 200.0, 401)
    core = ControllerCore(ReferencePath.from_points(x, np.zeros_like(x)), setup,
                          authentication=auth)
    for k in range(3):
        core.step(0.02 * k)
    for f in state.iterdir():
        f.unlink()
    state.rmdir()  # the state directory gone: the next block cannot be written
    frames, modes = [], []
    for k in range(3, 8):
        frames += core.step(0.02 * k)
        modes.append((core.mode.mode.name, core.mode.reason.name))
    assert auth.failure is not None and "freshness" in auth.failure
    assert ("FAULT", "INTERNAL_ERROR") in modes and core.counts["internal_errors"] == 1
    assert core.shutdown_frames(0.2)  # and the last frames still go out
    assert all(f.data[4] == 0xFF for f in frames[-3:])  # the last value: refused


def test_the_reservation_syncs_the_file_and_its_directory(tmp_path: Path,
                                                          monkeypatch) -> None:
    synced = []
    real = os.fsync

    def record(fd: int) -> None:
        synced.append(stat.S_ISDIR(os.fstat(fd).st_mode))
        real(fd)

    monkeypatch.setattr(os, "fsync", record)
    FreshnessReservation(tmp_path / "freshness").reserve()
    assert synced == [False, True]


def test_a_used_up_or_unreadable_freshness_file_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "freshness"
    f.write_text(f"{FRESHNESS_MAX}\n")
    with pytest.raises(ValueError, match="replace the key"):
        FreshnessReservation(f).reserve()
    f.write_bytes(b"\xff\xfe12")
    with pytest.raises(ValueError, match="freshness file"):
        FreshnessReservation(f).reserve()


@pytest.mark.skipif(os.getuid() != 0, reason="giving a file to another user needs root")
@pytest.mark.parametrize("uid", [1, 12345])
def test_a_key_file_of_another_user_is_refused(tmp_path: Path, uid: int) -> None:
    f = tmp_path / "k"
    write_key(f)
    os.chown(f, uid, uid)
    with pytest.raises(KeyFileError, match=f"owned by uid {uid}"):
        read_key(f)


def test_the_last_block_of_a_key_ends_at_its_last_value(tmp_path: Path) -> None:
    f = tmp_path / "freshness"
    f.write_text(f"{FRESHNESS_MAX - 10}\n")
    assert FreshnessReservation(f, block=64).reserve() == (FRESHNESS_MAX - 10, FRESHNESS_MAX)
    assert int(f.read_text()) == FRESHNESS_MAX


def test_the_driver_s_requests_are_authenticated_by_the_eps_and_checked_by_the_controller(
        ) -> None:
    """The emulated car signs DriverRequest with the key and sends its sync first; a controller
    with the key takes those and refuses an unsigned one (a forged takeover or release)."""
    plant = PlantNode(PlantConfig(driver=DriverParams(engage_at_s=0.0)), DB, key=KEY)
    frames = plant.advance(0.2)
    names = [DB.spec_by_id(f.arbitration_id).name for f in frames]  # type: ignore[union-attr]
    first = names.index("DriverRequest")
    assert names[first - 1] == "DriverRequestFreshness"
    x = np.linspace(0.0, 200.0, 401)
    core = ControllerCore(ReferencePath.from_points(x, np.zeros_like(x)),
                          authentication=SecOcSender(KEY))
    for f in frames:
        core.on_frame(f, f.timestamp)
    assert core.monitor.last_accepted_s.get("DriverRequest") is not None
    assert core.monitor.rejected == {}
    forged = Sender(DB, channel="intruder").pack(
        "DriverRequest", {"EngageRequest": 0, "BrakePressed": 1, "DriverSteerTorque": 5.0},
        timestamp=0.21)
    core.on_frame(forged, 0.21)
    assert core.monitor.rejected == {"mac_failed": 1}
    # and an EPS without the key sends them unsigned: a controller with one takes none
    unsigned = PlantNode(PlantConfig(driver=DriverParams(engage_at_s=0.0)), DB).advance(0.2)
    other = ControllerCore(ReferencePath.from_points(x, np.zeros_like(x)),
                           authentication=SecOcSender(KEY))
    for f in unsigned:
        other.on_frame(f, f.timestamp)
    assert other.monitor.last_accepted_s.get("DriverRequest") is None
    assert other.monitor.rejected["not_synchronized"] > 0


def test_a_freshness_attribute_of_0_says_a_message_is_no_sync(tmp_path: Path) -> None:
    """0 is the attribute's default: written out for a message, it serves nothing."""
    text = (ROOT / "dbc" / "vehicle.dbc").read_text()
    dbc = tmp_path / "explicit.dbc"
    dbc.write_text(text.replace('BA_ "E2EDataID" BO_ 256 4352;',
                                'BA_ "E2EDataID" BO_ 256 4352;\nBA_ "SecOCFreshnessOf" BO_ 256 0;'))
    db = load_database(dbc)
    assert db.spec("VehicleDynamics").secoc is None
    assert db.sync_for("SteeringCommand") == "SteeringCommandFreshness"
