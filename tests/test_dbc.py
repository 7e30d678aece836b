"""The DBC is the bus contract: it loads strictly and every signal survives the codec."""

from __future__ import annotations

import math

import cantools
import pytest

from dbc.codec import E2E_SIGNALS, Decoded, Receiver, Sender, default_dbc_path, load_database
from dbc.secoc import SECOC_SIGNALS

DB = load_database()
EXPECTED_CYCLES_MS = {
    "SteeringCommand": 20, "SteeringCommandFreshness": 500, "VehicleDynamics": 10,
    "SteeringStatus": 10, "PosePosition": 20, "PoseHeading": 20, "DriverRequest": 50,
    "DriverRequestFreshness": 500, "ControllerStatus": 20, "ControllerInfo": 1000,
}


def test_loads_in_strict_mode_with_the_expected_messages_and_cycle_times():
    db = cantools.database.load_file(str(default_dbc_path()), strict=True)
    assert {m.name: m.cycle_time for m in db.messages} == EXPECTED_CYCLES_MS
    assert all(not m.is_extended_frame and m.frame_id <= 0x7FF for m in db.messages)
    assert db.dbc.attributes["Baudrate"].value == 500_000


def test_every_message_and_signal_is_documented_and_fits_its_length():
    db = DB.cantools
    for m in db.messages:
        assert m.comment, m.name
        used = sum(s.length for s in m.signals)
        assert used <= 8 * m.length, m.name
        for s in m.signals:
            assert s.comment, f"{m.name}.{s.name}"
            assert s.start + s.length <= 8 * m.length
            assert s.minimum is not None and s.maximum is not None


def test_every_message_is_e2e_protected_with_a_unique_data_id():
    ids = [spec.data_id for spec in DB.messages]
    assert len(set(ids)) == len(ids)
    for spec in DB.messages:
        assert {s.name for s in spec.signals} >= set(E2E_SIGNALS)


def test_pose_resolution_is_one_centimetre_and_a_hundredth_of_a_degree():
    x = {s.name: s for s in DB.spec("PosePosition").signals}
    h = {s.name: s for s in DB.spec("PoseHeading").signals}
    assert x["PoseX"].scale <= 0.01 and x["PoseY"].scale <= 0.01
    assert math.degrees(h["PoseHeading"].scale) <= 0.01
    assert h["PoseHeading"].maximum >= 2 * math.pi - h["PoseHeading"].scale


def _cases():
    for spec in DB.messages:
        for sig in spec.payload_signals:
            for label in ("min", "min+step", "max-step", "max"):
                yield pytest.param(spec.name, sig.name, label, id=f"{spec.name}.{sig.name}-{label}")


@pytest.mark.parametrize(("message", "signal", "where"), list(_cases()))
def test_every_signal_round_trips_at_min_max_and_one_step(message: str, signal: str, where: str):
    spec = DB.spec(message)
    values = {s.name: max(s.minimum, min(s.maximum, 0.0)) for s in spec.payload_signals}
    sig = next(s for s in spec.payload_signals if s.name == signal)
    on_grid_min = math.ceil(sig.minimum / sig.scale - 1e-9) * sig.scale
    on_grid_max = math.floor(sig.maximum / sig.scale + 1e-9) * sig.scale
    value = {"min": on_grid_min, "min+step": on_grid_min + sig.scale,
             "max-step": on_grid_max - sig.scale, "max": on_grid_max}[where]
    values[signal] = value
    got = Receiver(DB).check(Sender(DB).pack(message, values))
    assert isinstance(got, Decoded)
    assert got.values[signal] == pytest.approx(value, abs=sig.scale * 1e-6)


def _valid_payload(spec) -> dict[str, float]:
    return {s.name: min(max(0.0, s.minimum), s.maximum) for s in spec.payload_signals}


@pytest.mark.parametrize("name", [m.name for m in DB.messages])
def test_the_range_check_is_cantools_strict_one_at_every_bound(name):
    """encode checks ranges itself (cantools then packs without checking): it must accept and
    refuse exactly what cantools' strict encode does, at each bound, within and beyond its
    millionth-of-a-quantum slack, and every value of a signal's value table."""
    spec = DB.spec(name)
    message = DB.cantools.get_message_by_name(name)
    # the SecOC fields are the codec's to fill, as the E2E ones are
    protection = {"E2E_CRC": 0, "E2E_Counter": 3} | {
        s.name: 0 for s in message.signals if s.name in SECOC_SIGNALS}
    for signal in spec.payload_signals:
        sig = message.get_signal_by_name(signal.name)
        slack = abs(sig.conversion.scale) * 1e-6
        values = [b + k * slack for b in (sig.minimum, sig.maximum) for k in (-2, -0.5, 0, 0.5, 2)]
        values += [float(v) for v in (sig.conversion.choices or {})]
        for value in values:
            payload = _valid_payload(spec) | {signal.name: value}
            try:
                message.encode(payload | protection, strict=True)
                accepted = True
            except cantools.database.EncodeError:
                accepted = False
            if accepted:
                DB.encode(name, payload, 3)
            else:
                with pytest.raises(ValueError, match=signal.name):
                    DB.encode(name, payload, 3)


_TEST_DBC = '''VERSION ""

NS_ :

BS_:

BU_: A B

BO_ 100 Probe: 8 A
 SG_ E2E_CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ E2E_Counter : 8|4@1+ (1,0) [0|15] "" B
 SG_ Level : 16|8@1+ (0.5,0) [0|100] "" B

BA_DEF_ BO_  "E2EDataID" INT 0 65535;
BA_DEF_DEF_  "E2EDataID" 0;
BA_ "E2EDataID" BO_ 100 77;
VAL_ 100 Level 255 "SNA" ;
'''


def test_a_value_table_entry_outside_the_range_is_encodable_as_cantools_has_it(tmp_path):
    """cantools skips the range check for a value in the signal's value table (a "signal not
    available" code above the range): encode does too, and still refuses other values."""
    dbc = tmp_path / "probe.dbc"
    dbc.write_text(_TEST_DBC)
    db = load_database(dbc)
    message = db.cantools.get_message_by_name("Probe")
    for value, ok in ((100.0, True), (127.5, True), (100.5, False), (-0.5, False)):
        try:
            message.encode({"E2E_CRC": 0, "E2E_Counter": 0, "Level": value}, strict=True)
            accepted = True
        except cantools.database.EncodeError:
            accepted = False
        assert accepted == ok, value
        if ok:
            assert db.encode("Probe", {"Level": value}, 0)
        else:
            with pytest.raises(ValueError, match="Level"):
                db.encode("Probe", {"Level": value}, 0)


def test_the_dbc_names_the_package_version_it_belongs_to():
    """The bus contract's VERSION is the software's: a recording or a car says which it is."""
    import tomllib
    from pathlib import Path

    import cantools

    root = Path(__file__).resolve().parent.parent
    version = tomllib.loads((root / "pyproject.toml").read_text())["project"]["version"]
    assert cantools.database.load_file(root / "dbc" / "vehicle.dbc").version == \
        f"tubesteer {version}"
