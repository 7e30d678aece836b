"""CRC-8 SAE J1850 and the E2E profile 1 protection of every frame."""

from __future__ import annotations

import random

import can
import e2e  # autosar-e2e: an independent implementation, used only as an oracle
import pytest

from dbc.codec import Decoded, Receiver, Rejected, RejectReason, Sender, load_database
from dbc.e2e import crc8_sae_j1850, e2e_p01_crc

DB = load_database()


def test_crc8_sae_j1850_standard_check_value():
    assert crc8_sae_j1850(b"123456789") == 0x4B


@pytest.mark.parametrize(
    ("payload", "expected"),
    [
        # autosar-e2e's published profile 1 vectors, data ID 0x123, DataIDMode BOTH
        (bytes(7), 0xCC),
        (bytes([0x01]) + bytes(6), 0x91),
    ],
)
def test_profile1_known_answers(payload: bytes, expected: int):
    assert e2e_p01_crc(0x123, payload) == expected


def test_profile1_matches_independent_implementation():
    rng = random.Random(7)
    for _ in range(500):
        data_id = rng.randrange(0x10000)
        data = bytearray(rng.randbytes(8))
        e2e.p01.e2e_p01_protect(data, data_id, increment_counter=False)  # whole frame
        assert e2e_p01_crc(data_id, bytes(data[1:])) == data[0]


def _steer(sender: Sender, angle: float = 0.01) -> can.Message:
    return sender.pack("SteeringCommand", {"SteerEnable": 1, "SteerAngleCmd": angle})


def test_counter_wraps_15_to_0_and_receiver_accepts_the_wrap():
    tx, rx = Sender(DB), Receiver(DB)
    counters = []
    for _ in range(40):
        got = rx.check(_steer(tx))
        assert isinstance(got, Decoded)
        assert got.lost_frames == 0
        counters.append(got.counter)
    assert counters[:17] == [*range(16), 0]
    assert counters[15:17] == [15, 0]


@pytest.mark.parametrize("bit", range(64))
def test_one_flipped_bit_anywhere_is_rejected(bit: int):
    tx, rx = Sender(DB), Receiver(DB)
    assert isinstance(rx.check(_steer(tx)), Decoded)
    msg = _steer(tx)
    data = bytearray(msg.data)
    data[bit // 8] ^= 1 << (bit % 8)
    msg.data = data
    got = rx.check(msg)
    assert isinstance(got, Rejected)
    # A flip in the counter nibble can still fail the CRC first; either way it is refused.
    assert got.reason is RejectReason.BAD_CRC


def test_repeated_counter_is_rejected():
    tx, rx = Sender(DB), Receiver(DB)
    msg = _steer(tx)
    assert isinstance(rx.check(msg), Decoded)
    again = rx.check(msg)
    assert isinstance(again, Rejected) and again.reason is RejectReason.COUNTER_REPEATED


def test_one_lost_frame_is_tolerated_and_counted_but_a_jump_is_rejected():
    tx, rx = Sender(DB), Receiver(DB)
    assert isinstance(rx.check(_steer(tx)), Decoded)
    _steer(tx)  # lost on the bus
    got = rx.check(_steer(tx))
    assert isinstance(got, Decoded) and got.lost_frames == 1
    for _ in range(3):  # three lost: beyond E2EMaxDeltaCounter = 2
        _steer(tx)
    jumped = rx.check(_steer(tx))
    assert isinstance(jumped, Rejected) and jumped.reason is RejectReason.COUNTER_JUMPED
    # the jumped counter is the new reference: the next frame in sequence is accepted
    assert isinstance(rx.check(_steer(tx)), Decoded)


def test_counters_are_kept_per_sender():
    tx_a, tx_b = Sender(DB, channel="a"), Sender(DB, channel="b")
    rx = Receiver(DB)
    for _ in range(3):
        assert isinstance(rx.check(_steer(tx_a)), Decoded)
        assert isinstance(rx.check(_steer(tx_b)), Decoded)


@pytest.mark.parametrize("length", [0, 1, 7, 9])
def test_wrong_length_is_rejected(length: int):
    msg = _steer(Sender(DB))
    data = (bytes(msg.data) + bytes(8))[:length]
    bad = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=data)
    got = Receiver(DB).check(bad)
    assert isinstance(got, Rejected) and got.reason is RejectReason.WRONG_LENGTH


def test_unknown_and_extended_ids_are_rejected():
    rx = Receiver(DB)
    unknown = can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8))
    assert rx.check(unknown).reason is RejectReason.UNKNOWN_ID
    msg = _steer(Sender(DB))
    ext = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=True, data=msg.data)
    assert rx.check(ext).reason is RejectReason.UNKNOWN_ID


def test_remote_frame_is_rejected():
    rtr = can.Message(arbitration_id=0x80, is_extended_id=False, is_remote_frame=True, dlc=8)
    assert Receiver(DB).check(rtr).reason is RejectReason.NOT_DATA_FRAME


def test_value_out_of_range_with_a_valid_crc_is_rejected():
    # LatAccel's DBC range is +-30 m/s^2; its 16-bit field can carry +-32.767.
    spec = DB.spec("VehicleDynamics")
    data = bytearray(DB.encode("VehicleDynamics",
                               {"VehicleSpeed": 10.0, "YawRate": 0.0, "LatAccel": 0.0}, 0))
    data[6:8] = (31_000).to_bytes(2, "little", signed=True)
    data[0] = e2e_p01_crc(spec.data_id, bytes(data[1:]))
    msg = can.Message(arbitration_id=spec.frame_id, is_extended_id=False, data=data)
    got = Receiver(DB).check(msg)
    assert isinstance(got, Rejected) and got.reason is RejectReason.OUT_OF_RANGE
    assert "LatAccel" in got.detail


def test_pack_refuses_out_of_range_or_non_finite_values():
    tx = Sender(DB)
    with pytest.raises(ValueError, match="SteerAngleCmd"):
        tx.pack("SteeringCommand", {"SteerEnable": 1, "SteerAngleCmd": float("nan")})
    with pytest.raises(ValueError):
        tx.pack("SteeringCommand", {"SteerEnable": 1, "SteerAngleCmd": 0.5})
    with pytest.raises(ValueError, match="missing"):
        tx.pack("SteeringCommand", {"SteerEnable": 1})
    # a refused pack does not consume a counter value
    assert tx.next_counter("SteeringCommand") == 0


def _dynamics_with_raw(field: slice, raw: int) -> can.Message:
    spec = DB.spec("VehicleDynamics")
    data = bytearray(DB.encode("VehicleDynamics",
                               {"VehicleSpeed": 10.0, "YawRate": 0.0, "LatAccel": 0.0}, 0))
    data[field] = raw.to_bytes(2, "little", signed=True)
    data[0] = e2e_p01_crc(spec.data_id, bytes(data[1:]))
    return can.Message(arbitration_id=spec.frame_id, is_extended_id=False, data=data)


@pytest.mark.parametrize("sign", [1, -1])
def test_a_value_at_the_range_limit_decodes_and_one_quantum_past_is_rejected(sign: int):
    """YawRate's range +-3 rad/s falls on a quantum (0.0001): 30000 raw is the limit itself,
    30001 one quantum past it (the codec's slack is half a quantum, not one)."""
    at = Receiver(DB).check(_dynamics_with_raw(slice(4, 6), sign * 30_000))
    assert isinstance(at, Decoded) and at.values["YawRate"] == pytest.approx(sign * 3.0)
    past = Receiver(DB).check(_dynamics_with_raw(slice(4, 6), sign * 30_001))
    assert isinstance(past, Rejected) and past.reason is RejectReason.OUT_OF_RANGE


def test_a_frame_whose_dlc_disagrees_with_its_data_is_rejected():
    msg = _steer(Sender(DB))
    for dlc in (7, 6):  # the data are 8 bytes, the DLC says fewer
        bad = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False,
                          data=msg.data, dlc=dlc, check=False)
        got = Receiver(DB).check(bad)
        assert isinstance(got, Rejected) and got.reason is RejectReason.WRONG_LENGTH, dlc


def test_the_data_id_and_the_counter_are_checked_at_their_bounds():
    assert 0 <= e2e_p01_crc(0, bytes(7)) <= 255 and 0 <= e2e_p01_crc(0xFFFF, bytes(7)) <= 255
    for bad in (-1, 0x10000):
        with pytest.raises(ValueError, match="data ID"):
            e2e_p01_crc(bad, bytes(7))
    values = {"SteerEnable": 1, "SteerAngleCmd": 0.0}
    assert len(DB.encode("SteeringCommand", values, 15)) == 8
    for bad in (-1, 16):
        with pytest.raises(ValueError, match="counter"):
            DB.encode("SteeringCommand", values, bad)


def test_pack_refuses_an_infinite_value_on_a_value_table_signal():
    for bad in (float("inf"), float("-inf"), float("nan")):
        with pytest.raises(ValueError, match="SteerEnable"):
            DB.encode("SteeringCommand", {"SteerEnable": bad, "SteerAngleCmd": 0.0}, 0)
