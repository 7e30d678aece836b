"""The MCAP recording: every frame comes back equal, decoded topics carry the right values, the
python-can plug-in records and replays, and a recorder killed mid-run leaves readable chunks."""

from __future__ import annotations

import base64
import io
import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
import uuid
from fractions import Fraction
from importlib.metadata import entry_points
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from dbc.codec import COUNTER_SIGNAL, Sender, load_database
from hil.json_schema import (
    check_schema,
    nullable,
    number_array_field,
    number_field,
    object_schema,
    string_field,
)
from hil.mcap_format import FRAME_SCHEMA, FRAMES_TOPIC, decoded_topic
from hil.mcap_io import MCAPReader, MCAPWriter
from hil.mcap_reader import TruncatedRecordingError, inspect_recording, iter_frames, iter_messages
from hil.mcap_recover import recover_recording
from hil.recorder import Recorder, RecorderConfig

DB = load_database()
REPO = Path(__file__).resolve().parents[1]
PLUGIN = {"can.io.message_writer": "hil.mcap_io:MCAPWriter",
          "can.io.message_reader": "hil.mcap_io:MCAPReader"}
FLAGS = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc",
         "is_fd", "bitrate_switch", "error_state_indicator", "is_rx")


def _require_plugin() -> None:
    for group, target in PLUGIN.items():
        found = {ep.name: ep.value for ep in entry_points(group=group)}
        if found.get(".mcap") != target:
            pytest.fail(f"the python-can .mcap plug-in is not installed: pyproject.toml needs "
                        f"[project.entry-points.\"{group}\"] \".mcap\" = \"{target}\" and a "
                        f"reinstall (pip install -e .); entry points seen: {found}")


def _exact_ns(timestamp_s: float) -> int:
    return round(Fraction(timestamp_s) * 10**9)


def _assert_same_frame(got: can.Message, sent: can.Message) -> None:
    for name in FLAGS:
        assert getattr(got, name) == getattr(sent, name), (name, got, sent)
    assert bytes(got.data) == bytes(sent.data), (got, sent)
    assert _exact_ns(got.timestamp) == _exact_ns(sent.timestamp), (got.timestamp, sent.timestamp)
    assert got.channel == (None if sent.channel in (None, "") else str(sent.channel))


def _env() -> dict[str, str]:
    paths = [str(REPO), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(paths), "PYTHONUNBUFFERED": "1"}


def _odd_frames() -> list[can.Message]:
    """Frames a bus can carry that the DBC rejects, plus good ones, with awkward time stamps."""
    tx = Sender(DB, channel="car")
    good = tx.pack("SteeringCommand", {"SteerEnable": 1, "SteerAngleCmd": 0.1}, timestamp=0.0)
    bad_crc = bytearray(good.data)
    bad_crc[0] ^= 0xFF
    return [
        good,
        can.Message(timestamp=1e-9, arbitration_id=0x7FF, data=b"\x01\x02", channel=0,
                    is_extended_id=False),
        can.Message(timestamp=1.5, arbitration_id=0x80, data=bytes(bad_crc), channel="car",
                    is_extended_id=False),
        can.Message(timestamp=2.0, arbitration_id=0x80, data=b"\x00" * 3, channel="car",
                    is_extended_id=False),
        can.Message(timestamp=2.5, arbitration_id=0x80, is_extended_id=True, data=good.data),
        can.Message(timestamp=3.0, arbitration_id=0x80, is_remote_frame=True, dlc=8,
                    is_extended_id=False),
        can.Message(timestamp=3.5, is_error_frame=True, arbitration_id=0x20000080,
                    is_extended_id=True, channel="car"),
        can.Message(timestamp=4.0, arbitration_id=0x1FFFFFFF, is_extended_id=True, is_fd=True,
                    bitrate_switch=True, error_state_indicator=True, data=bytes(range(64))),
        can.Message(timestamp=4.5, arbitration_id=0x123, data=b"", is_extended_id=False,
                    is_rx=False),
        can.Message(timestamp=1_700_000_000.123456789, arbitration_id=0x100, dlc=5,
                    data=b"\x01\x02", is_extended_id=False, check=False),
        can.Message(timestamp=17_999_999_999.999998, arbitration_id=0x1, data=b"\xff" * 8,
                    is_extended_id=False),
    ]


# ---------------------------------------------------------------------------------------------
# Frames round-trip through can.LogReader


def test_every_frame_reads_back_equal_through_can_logreader(tmp_path: Path):
    _require_plugin()
    sent = _odd_frames()
    path = tmp_path / "frames.mcap"
    with Recorder(path, DB) as rec:
        for msg in sent:
            rec.on_message_received(msg)
    assert rec.stats.frames_seen == rec.stats.frames_recorded == len(sent)
    with can.LogReader(path) as reader:
        assert isinstance(reader, MCAPReader)
        got = list(reader)
    assert len(got) == len(sent)
    for g, s in zip(got, sent, strict=True):
        _assert_same_frame(g, s)
    # a Unix-time stamp survives exactly, not just to the nanosecond
    assert got[-2].timestamp == sent[-2].timestamp


_ids = st.one_of(
    st.tuples(st.integers(0, 0x7FF), st.just(False)),
    st.tuples(st.integers(0, 0x1FFFFFFF), st.just(True)),
)
_times = st.one_of(st.floats(0.0, 4e9, allow_nan=False),
                   st.integers(0, 2**63).map(lambda ns: ns / 1e9))


@st.composite
def _frames(draw) -> can.Message:
    arbitration_id, extended = draw(_ids)
    fd = draw(st.booleans())
    data = draw(st.binary(max_size=64 if fd else 8))
    return can.Message(timestamp=draw(_times), arbitration_id=arbitration_id,
                       is_extended_id=extended, is_fd=fd, data=data,
                       is_remote_frame=draw(st.booleans()) and not fd,
                       is_error_frame=draw(st.booleans()),
                       bitrate_switch=fd and draw(st.booleans()),
                       channel=draw(st.sampled_from([None, "can0", "virtual-x"])),
                       dlc=draw(st.integers(0, 64)) if draw(st.booleans()) else None,
                       check=False)


@settings(max_examples=40, deadline=None)
@given(st.lists(_frames(), min_size=1, max_size=30))
def test_arbitrary_frames_round_trip_to_the_nanosecond(frames):
    _require_plugin()
    buf = io.BytesIO()
    rec = Recorder(buf, DB, config=RecorderConfig(chunk_size_bytes=512))
    for msg in frames:
        rec.on_message_received(msg)
    rec.close()
    got = list(MCAPReader(io.BytesIO(buf.getvalue())))
    assert len(got) == len(frames)
    for g, s in zip(got, frames, strict=True):
        _assert_same_frame(g, s)


# ---------------------------------------------------------------------------------------------
# Decoded topics


def _grid_values(spec, fraction: float) -> dict[str, float]:
    def on_grid(s):
        return min(s.minimum + round(fraction * (s.maximum - s.minimum) / s.scale) * s.scale,
                   s.maximum)
    return {s.name: on_grid(s) for s in spec.payload_signals}


def test_a_run_clock_is_written_from_its_origin_and_read_back_on_either_clock(tmp_path: Path):
    from hil.mcap_reader import inspect_recording, iter_frames, iter_messages

    origin = 1_798_000_000_000_000_000  # 2026-12-23 in ns since the epoch
    path = tmp_path / "run.mcap"
    with Recorder(path, DB, time_origin_ns=origin) as rec:
        rec.add_topic("/x", "X", {"type": "object", "properties": {"v": {"type": "number"}}})
        with pytest.raises(ValueError, match="recorder's own"):
            rec.add_metadata("clock", {"origin_ns": "0"})
        rec.on_message_received(can.Message(timestamp=0.02, arbitration_id=0x7FF,
                                            is_extended_id=False, data=b"\x01"))
        rec.write("/x", 40_000_000, {"v": 1.0})
    assert inspect_recording(path).metadata["clock"] == {"origin_ns": str(origin)}
    assert [m.timestamp for m in iter_frames(path)] == [0.02]
    assert [m.timestamp for m in iter_frames(path, clock="recorded")] == [origin * 1e-9 + 0.02]
    assert [m.log_time_ns for m in iter_messages(path, ("/x",))] == [40_000_000]
    assert [m.log_time_ns for m in iter_messages(path, ("/x",), clock="recorded")] == [
        origin + 40_000_000]
    with can.LogReader(path) as reader:  # python-can reads the times as written
        assert [m.timestamp for m in reader] == [origin * 1e-9 + 0.02]
    with pytest.raises(ValueError, match="clock must be one of"):
        list(iter_frames(path, clock="wall"))
    for bad in (-1, 1.5, True, 2**63):
        with pytest.raises(ValueError, match="time_origin_ns"):
            Recorder(tmp_path / "bad.mcap", DB, time_origin_ns=bad)


def test_decoded_topics_carry_the_values_sent_and_bad_frames_stay_raw(tmp_path: Path):
    tx = Sender(DB, channel="car")
    sent: dict[str, list[tuple[int, dict[str, float], int]]] = {}
    path = tmp_path / "decoded.mcap"
    t = 10.0
    with Recorder(path, DB) as rec:
        for fraction in (0.0, 0.3, 0.5, 1.0):
            for spec in DB.messages:
                values = _grid_values(spec, fraction)
                counter = tx.next_counter(spec.name)
                t += 0.001
                rec.record_frame(tx.pack(spec.name, values, timestamp=t))
                sent.setdefault(spec.name, []).append((_exact_ns(t), values, counter))
        for msg in _odd_frames()[1:]:
            rec.record_frame(msg)
    stats = rec.stats
    n_good = 4 * len(DB.messages)
    assert stats.frames_decoded == n_good
    assert stats.frames_undecoded == {"unknown_id": 6, "bad_crc": 1, "wrong_length": 2,
                                      "not_data_frame": 1}, stats.frames_undecoded

    info = inspect_recording(path)
    assert info.complete and info.problem is None
    assert info.message_counts[FRAMES_TOPIC] == n_good + len(_odd_frames()) - 1
    assert json.loads(info.metadata["recorder"]["frames_undecoded"]) == stats.frames_undecoded
    for spec in DB.messages:
        topic = decoded_topic(spec.name)
        got = list(iter_messages(path, [topic]))
        assert [m.log_time_ns for m in got] == [ns for ns, _, _ in sent[spec.name]]
        for m, (_, values, counter) in zip(got, sent[spec.name], strict=True):
            assert m.data[COUNTER_SIGNAL] == counter
            assert set(m.data) == {*values, COUNTER_SIGNAL}
            for s in spec.payload_signals:
                assert isinstance(m.data[s.name], float)
                assert abs(m.data[s.name] - values[s.name]) <= s.scale / 2 + 1e-12, s.name
        schema = info.schemas[topic]
        check_schema(schema)
        assert spec.name in schema["title"]
        for s in spec.payload_signals:
            prop = schema["properties"][s.name]
            assert prop["type"] == "number"
            assert s.comment in prop["description"]
            if s.unit:
                assert f"[{s.unit}]" in prop["title"]


def test_the_frame_schema_is_one_foxglove_can_show():
    check_schema(FRAME_SCHEMA)
    assert FRAME_SCHEMA["properties"]["data"] == {
        "type": "string", "contentEncoding": "base64", "description": "payload bytes, base64"}
    assert set(FRAME_SCHEMA["required"]) == {"arbitration_id", "is_extended_id",
                                             "is_remote_frame", "is_error_frame", "dlc", "data",
                                             "channel"}
    buf = io.BytesIO()
    with Recorder(buf, DB) as rec:
        rec.record_frame(_odd_frames()[0])
    reader = make_reader(io.BytesIO(buf.getvalue()))
    schema, channel, message = next(reader.iter_messages(topics=[FRAMES_TOPIC]))
    assert (channel.message_encoding, schema.encoding) == ("json", "jsonschema")
    assert message.log_time == message.publish_time == 0
    record = json.loads(message.data)
    assert base64.b64decode(record["data"]) == bytes(_odd_frames()[0].data)
    assert record["channel"] == "car" and record["dlc"] == 8


# ---------------------------------------------------------------------------------------------
# Typed topics and metadata


INTERNALS = object_schema("ControllerInternals", "what the controller computed this cycle", {
    "estimate": number_array_field("estimated error state [e_y, de_y, e_psi, de_psi]"),
    "tube_margin_m": number_field("tightening of the e_y bound", "m"),
    "solver_time_s": number_field("QP solve wall time", "s"),
    "cycle": {"type": "integer", "description": "cycle number"},
    "slack_used": {"type": "boolean", "description": "a softened constraint needed slack"},
    "mode": string_field("controller mode"),
    "plan": {"type": "array", "items": {"type": "object", "properties": {
        "t_s": number_field("time of the step", "s"),
        "delta_rad": number_field("nominal steering", "rad")}, "required": ["t_s"]}},
}, required=["estimate", "tube_margin_m", "solver_time_s", "cycle"])


def test_typed_topics_and_metadata_round_trip(tmp_path: Path):
    path = tmp_path / "typed.mcap"
    sent = []
    with Recorder(path, DB) as rec:
        rec.add_topic("/controller/internals", "tubesteer.ControllerInternals", INTERNALS)
        rec.add_metadata("scenario", {"name": "dlc_80_mu06", "speed_mps": "22.22"})
        rec.add_metadata("version", {"tubesteer": "0.1.0"})
        for k in range(5):
            msg = {"estimate": np.array([0.1, -0.2, 0.01 * k, 0.0]),
                   "tube_margin_m": np.float64(0.05), "solver_time_s": 1e-4 * (k + 1),
                   "cycle": np.int64(k), "slack_used": np.bool_(k == 3), "mode": "ACTIVE",
                   "plan": [{"t_s": 0.02 * i, "delta_rad": -0.001 * i} for i in range(4)]}
            rec.write("/controller/internals", 20_000_000 * k, msg)
            sent.append(msg)
        rec.write("/controller/internals", 10**11, {"estimate": [], "tube_margin_m": 0,
                                                    "solver_time_s": 0.0, "cycle": 5})
    got = list(iter_messages(path, ["/controller/internals"]))
    assert [m.log_time_ns for m in got] == [20_000_000 * k for k in range(5)] + [10**11]
    for m, s in zip(got, sent, strict=False):
        assert m.data["estimate"] == pytest.approx(list(s["estimate"]), abs=0)
        assert m.data["cycle"] == int(s["cycle"]) and m.data["slack_used"] is bool(s["slack_used"])
        assert m.data["plan"][3] == {"t_s": 0.06, "delta_rad": -0.003}
    assert got[-1].data == {"estimate": [], "tube_margin_m": 0.0, "solver_time_s": 0.0,
                            "cycle": 5}
    info = inspect_recording(path)
    assert info.schemas["/controller/internals"] == INTERNALS
    assert info.metadata["scenario"] == {"name": "dlc_80_mu06", "speed_mps": "22.22"}
    assert info.metadata["version"] == {"tubesteer": "0.1.0"}
    assert (info.start_ns, info.end_ns) == (0, 10**11)


def test_a_nullable_field_takes_none_and_reads_back_as_none(tmp_path: Path):
    """``nullable`` fields (``"type": [leaf, "null"]``) hold None where the producer has no
    finite number; a NaN is still refused."""
    schema = object_schema("N", "nullable fields", {
        "x": nullable(number_field("a scalar")), "v": nullable(number_array_field("a list"))})
    path = tmp_path / "nullable.mcap"
    with Recorder(path, DB) as rec:
        rec.add_topic("/n", "N", schema)
        rec.write("/n", 0, {"x": None, "v": [1.0, None]})
        rec.write("/n", 1, {"x": 2.0, "v": []})
        with pytest.raises(ValueError, match="x is nan"):
            rec.write("/n", 2, {"x": float("nan"), "v": []})
    assert [m.data for m in iter_messages(path, ["/n"])] == [{"x": None, "v": [1.0, None]},
                                                            {"x": 2.0, "v": []}]


def _rec() -> Recorder:
    rec = Recorder(io.BytesIO(), DB)
    rec.add_topic("/controller/internals", "tubesteer.ControllerInternals", INTERNALS)
    return rec


_GOOD = {"estimate": [0.0] * 4, "tube_margin_m": 0.1, "solver_time_s": 1e-4, "cycle": 1}


@pytest.mark.parametrize(("call", "message"), [
    (lambda r: r.write("/plant/truth", 0, {}), "'/plant/truth' was not added with add_topic"),
    (lambda r: r.write("/controller/internals", 0, {**_GOOD, "estimate": [0.0, float("nan")]}),
     r"estimate\[1\] is nan"),
    (lambda r: r.write("/controller/internals", 0, {**_GOOD, "tube_margin_m": float("inf")}),
     "tube_margin_m is inf"),
    (lambda r: r.write("/controller/internals", 0, {**_GOOD, "cycle": 1.5}),
     "cycle = 1.5 is not an integer"),
    (lambda r: r.write("/controller/internals", 0, {**_GOOD, "mode": 3}),
     "mode = 3 is not a string"),
    (lambda r: r.write("/controller/internals", 0, {**_GOOD, "solver_time_s": True}),
     "solver_time_s = True is not a number"),
    (lambda r: r.write("/controller/internals", 0, {**_GOOD, "plan": [{"delta_rad": 0.0}]}),
     r"plan\[0\]: missing required fields \['t_s'\]"),
    (lambda r: r.write("/controller/internals", 0, {**_GOOD, "extra": 1}),
     r"unknown fields \['extra'\]"),
    (lambda r: r.write("/controller/internals", 0, {"estimate": []}),
     "missing required fields"),
    (lambda r: r.write("/controller/internals", -1, _GOOD), "log_time_ns = -1"),
    (lambda r: r.add_topic("/controller/internals", "x", INTERNALS), "already registered"),
    (lambda r: r.add_topic("/can/decoded/Mine", "x", INTERNALS), "belongs to the recorder"),
    (lambda r: r.add_topic("truth", "x", INTERNALS), "must be a string starting with '/'"),
    (lambda r: r.add_topic("/x", "x", {"type": "number"}), "must describe an object"),
    (lambda r: r.add_topic("/x", "x", {"type": "object", "properties": {
        "a": {"type": ["number", "string"]}}}), r"a: type \['number', 'string'\]: the only union"),
    (lambda r: r.add_topic("/x", "x", {"type": "object", "properties": {
        "v": {"type": "array"}}}), r"v\[\]: a schema node must be an object"),
    (lambda r: r.add_topic("/x", "x", {"type": "object", "properties": {}, "required": ["a"]}),
     r"'required' names unknown properties \['a'\]"),
    (lambda r: r.add_metadata("scenario", {"speed_mps": 22.2}), "'speed_mps' = 22.2"),
    (lambda r: r.add_metadata("recorder", {}), "the recorder's own"),
])
def test_bad_input_gets_an_error_naming_what_is_wrong(call, message):
    rec = _rec()
    with pytest.raises(ValueError, match=message):
        call(rec)
    rec.close()


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"chunk_size_bytes": 0}, "chunk_size_bytes = 0"),
    ({"flush_interval_s": float("nan")}, "flush_interval_s = nan"),
    ({"compression": "gzip"}, "compression = 'gzip'"),
])
def test_bad_recorder_config_is_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RecorderConfig(**kwargs)


def test_plugin_options_are_checked(tmp_path: Path):
    with pytest.raises(ValueError, match="cannot be appended"):
        MCAPWriter(tmp_path / "a.mcap", append=True)
    with pytest.raises(TypeError, match=r"unknown options \['chunk_size'\]"):
        MCAPWriter(tmp_path / "b.mcap", chunk_size=10)
    with MCAPWriter(tmp_path / "c.mcap", decode=False, chunk_size_bytes=100,
                    compression="none") as writer:
        writer.on_message_received(_odd_frames()[0])
    assert writer.recorder.stats.frames_undecoded == {"no_dbc": 1}
    assert inspect_recording(tmp_path / "c.mcap").message_counts == {FRAMES_TOPIC: 1}


def test_a_file_that_is_not_mcap_is_refused_clearly(tmp_path: Path):
    path = tmp_path / "x.mcap"
    path.write_bytes(b"date,id,data\n" * 10)
    with pytest.raises(ValueError, match="is not an MCAP file"):
        list(iter_frames(path))


def test_the_listener_never_raises_and_counts_what_it_could_not_write():
    rec = Recorder(io.BytesIO(), DB)
    rec.on_message_received(can.Message(timestamp=5.0, arbitration_id=1))
    rec.on_message_received(can.Message(timestamp=float("nan"), arbitration_id=2))
    rec.on_message_received(can.Message(timestamp=-1.0, arbitration_id=3))
    rec.close()
    rec.on_message_received(can.Message(timestamp=6.0, arbitration_id=4))
    stats = rec.stats
    assert (stats.frames_recorded, stats.frames_bad_timestamp, stats.frames_lost) == (3, 2, 1)
    with pytest.raises(RuntimeError, match="closed"):
        rec.record_frame(can.Message(timestamp=6.0))


# ---------------------------------------------------------------------------------------------
# Chunking and truncation


def test_a_chunk_is_closed_after_the_flush_interval_even_on_a_quiet_bus():
    now = [100.0]
    buf = io.BytesIO()
    rec = Recorder(buf, DB, config=RecorderConfig(flush_interval_s=1.0), clock=lambda: now[0])
    rec.record_frame(can.Message(timestamp=1.0, arbitration_id=1))
    now[0] += 0.5
    rec.record_frame(can.Message(timestamp=1.5, arbitration_id=2))
    assert rec.stats.chunks_closed == 0
    assert list(iter_frames(io.BytesIO(buf.getvalue()))) == []
    now[0] += 0.6
    rec.record_frame(can.Message(timestamp=2.1, arbitration_id=3))
    assert rec.stats.chunks_closed == 1 and rec.stats.frames_flushed == 3
    assert [m.arbitration_id for m in iter_frames(io.BytesIO(buf.getvalue()))] == [1, 2, 3]
    rec.close()


def _numbered(i: int) -> can.Message:
    return can.Message(timestamp=i * 1e-3, arbitration_id=0x600 + i % 16, is_extended_id=False,
                       data=i.to_bytes(4, "little") + b"\xa5\x5a")


def test_a_file_cut_anywhere_reads_back_every_complete_chunk():
    STEPS = 120
    buf = io.BytesIO()
    tx = Sender(DB)
    with Recorder(buf, DB, config=RecorderConfig(chunk_size_bytes=1500)) as rec:
        rec.add_topic("/plant/truth", "Truth", object_schema("Truth", "ground truth", {
            "i": {"type": "integer", "description": "step"}}))
        for i in range(STEPS):
            rec.record_frame(_numbered(i))
            rec.record_frame(tx.pack("SteeringCommand", {"SteerEnable": 1, "SteerAngleCmd": 0.0},
                                     timestamp=i * 1e-3))
            rec.write("/plant/truth", round(i * 1e6), {"i": i})
    data = buf.getvalue()
    # mcap's own seeking reader gives the chunk layout, independently of the reader under test
    chunks = make_reader(io.BytesIO(data)).get_summary().chunk_indexes
    assert len(chunks) > 10
    cuts = sorted({*range(0, len(data), len(data) // 150),
                   *(c.chunk_start_offset + c.chunk_length + d for c in chunks for d in (-1, 0))})
    for cut in cuts:
        done = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
        last_ns = max((c.message_end_time for c in done), default=-1)
        ids, truth = [], []
        for m in iter_messages(io.BytesIO(data[:cut]), [FRAMES_TOPIC, "/plant/truth"]):
            if m.topic == "/plant/truth":
                truth.append(m.data["i"])
            elif m.data["arbitration_id"] >= 0x600:
                ids.append(int.from_bytes(base64.b64decode(m.data["data"])[:4], "little"))
        assert ids == list(range(len(ids))), cut
        assert len(ids) >= sum(1 for i in range(STEPS) if _exact_ns(i * 1e-3) <= last_ns), cut
        assert truth == list(range(len(truth))), cut
    info = inspect_recording(io.BytesIO(data[: len(data) // 2]))
    assert not info.complete and "cut short" in info.problem
    with pytest.raises(TruncatedRecordingError, match="cut short"):
        list(iter_frames(io.BytesIO(data[: len(data) // 2]), strict=True))
    assert inspect_recording(io.BytesIO(data)).complete


_KILLED_WRITER = textwrap.dedent("""
    import sys
    import can
    from dbc.codec import Sender, load_database
    from hil.json_schema import object_schema
    from hil.recorder import Recorder, RecorderConfig
    db = load_database(); tx = Sender(db)
    rec = Recorder(sys.argv[1], db, config=RecorderConfig(chunk_size_bytes=4096,
                                                          flush_interval_s=3600.0))
    rec.add_topic("/plant/truth", "Truth", object_schema("Truth", "step", {
        "i": {"type": "integer", "description": "step"}}))
    rec.add_metadata("scenario", {"name": "killed"})
    reported = 0
    for i in range(10_000_000):
        t = i * 1e-3
        rec.record_frame(can.Message(timestamp=t, arbitration_id=0x600, is_extended_id=False,
                                     data=i.to_bytes(4, "little")))
        rec.record_frame(tx.pack("SteeringCommand", {"SteerEnable": 1, "SteerAngleCmd": 0.0},
                                 timestamp=t))
        rec.write("/plant/truth", i * 1_000_000, {"i": i})
        flushed = rec.stats.frames_flushed
        if flushed != reported:
            reported = flushed
            print(flushed, flush=True)
""")


@pytest.mark.timeout(60)
def test_a_recorder_killed_with_sigkill_leaves_its_complete_chunks(tmp_path: Path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(path)], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        reports = []
        while len(reports) < 8:
            line = proc.stdout.readline()
            assert line, f"the writer died: {proc.stderr.read()}"
            reports.append(int(line))
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read()
    flushed_frames = reports[-1]
    info = inspect_recording(path)
    assert not info.complete and info.problem is not None
    assert "recorder" not in info.metadata and info.metadata["scenario"] == {"name": "killed"}
    numbered = [m for m in iter_frames(path) if m.arbitration_id == 0x600]
    ids = [int.from_bytes(m.data, "little") for m in numbered]
    assert ids == list(range(len(ids)))
    # every frame reported flushed before the kill is in the file: at most the open chunk is lost
    assert 2 * len(ids) >= flushed_frames
    truth = [m.data["i"] for m in iter_messages(path, ["/plant/truth"])]
    assert truth == list(range(len(truth))) and len(truth) >= len(ids) - 1
    assert len(list(iter_messages(path, [decoded_topic("SteeringCommand")]))) >= len(ids) - 1


_STARTED_WRITER = textwrap.dedent("""
    import sys, time
    import can
    from dbc.codec import Sender, load_database
    from hil.json_schema import object_schema
    from hil.recorder import Recorder, RecorderConfig
    db = load_database(); tx = Sender(db)
    rec = Recorder(sys.argv[1], db, config=RecorderConfig(flush_interval_s=3600.0))
    rec.add_topic("/plant/truth", "Truth", object_schema("Truth", "step", {
        "i": {"type": "integer", "description": "step"}}))
    rec.add_metadata("scenario", {"name": "started"})
    for i in range(int(sys.argv[2])):  # frames that stay in the open chunk
        rec.record_frame(tx.pack("SteeringCommand", {"SteerEnable": 1, "SteerAngleCmd": 0.0},
                                 timestamp=i * 0.02))
    print("started", flush=True)
    time.sleep(60)
""")


@pytest.mark.timeout(60)
@pytest.mark.parametrize("frames", [0, 5])
def test_a_recorder_killed_before_its_first_chunk_leaves_header_schemas_and_channels(
        tmp_path: Path, caplog, frames: int):
    path = tmp_path / "started.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _STARTED_WRITER, str(path), str(frames)],
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline() == "started\n", proc.stderr.read()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    # mcap's own stream reader: the records up to the cut, none of them cut
    records = []
    with path.open("rb") as f, pytest.raises(EndOfFile):
        for record in StreamReader(f).records:
            records.append(record)
    assert isinstance(records[0], Header) and records[0].library.startswith("tubesteer")
    topics = {FRAMES_TOPIC, "/plant/truth"} | ({decoded_topic("SteeringCommand")} if frames
                                                else set())
    assert {r.topic for r in records if isinstance(r, Channel)} == topics
    schemas = {r.id for r in records if isinstance(r, Schema)}
    assert len(schemas) == len(topics)
    assert all(r.schema_id in schemas for r in records if isinstance(r, Channel))
    assert not any(isinstance(r, Message) for r in records)  # the open chunk is lost
    assert [r.metadata for r in records if isinstance(r, Metadata)] == [{"name": "started"}]
    # the project's reader reads it as what it is: cut short, said out loud
    with caplog.at_level(logging.WARNING, logger="hil.mcap_reader"):
        assert list(iter_frames(path)) == []
    assert "cut short" in caplog.text and "read 0 messages" in caplog.text
    # and recovered it is a complete, valid MCAP file: no message, every schema and channel
    out = tmp_path / "recovered.mcap"
    report = recover_recording(path, out)
    assert report.messages == 0 and report.metadata == 1
    with out.open("rb") as f:
        summary = make_reader(f, validate_crcs=True).get_summary()
    assert {c.topic for c in summary.channels.values()} == topics
    assert len(summary.schemas) == len(topics) and summary.statistics.message_count == 0
    assert inspect_recording(out).complete


# ---------------------------------------------------------------------------------------------
# The python-can plug-in on a bus


@pytest.mark.bus
@pytest.mark.timeout(60)
def test_can_logger_factory_records_a_virtual_bus(tmp_path: Path):
    _require_plugin()
    channel = f"rec-{uuid.uuid4().hex}"
    path = tmp_path / "virtual.mcap"
    tx = Sender(DB)
    sent = [tx.pack("VehicleDynamics", {"VehicleSpeed": 16.67, "YawRate": 0.01 * i,
                                        "LatAccel": -0.1 * i}, timestamp=1000.0 + 0.01 * i)
            for i in range(40)]
    sent += [can.Message(timestamp=1000.5, arbitration_id=0x1ABCDE, is_extended_id=True,
                         data=b"\x00\xff")]
    logger = can.Logger(path)
    assert isinstance(logger, MCAPWriter)
    with can.Bus(interface="virtual", channel=channel, receive_own_messages=False) as rx_bus, \
            can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) as tx_bus:
        notifier = can.Notifier(rx_bus, [logger], timeout=0.05)
        for msg in sent:
            tx_bus.send(msg)
        deadline = time.monotonic() + 10.0
        while logger.recorder.stats.frames_seen < len(sent) and time.monotonic() < deadline:
            time.sleep(0.01)
        notifier.stop()
    logger.stop()
    got = list(iter_frames(path))
    assert len(got) == len(sent)
    for g, s in zip(got, sent, strict=True):
        for name in FLAGS:
            assert getattr(g, name) == getattr(s, name), name
        assert (bytes(g.data), g.channel) == (bytes(s.data), channel)
        assert _exact_ns(g.timestamp) == _exact_ns(s.timestamp)
    yaw = [m.data["YawRate"] for m in iter_messages(path, [decoded_topic("VehicleDynamics")])]
    assert yaw == pytest.approx([0.01 * i for i in range(40)], abs=5e-5)
    with can.LogReader(path) as reader:
        assert [bytes(m.data) for m in reader] == [bytes(m.data) for m in sent]


@pytest.mark.bus
@pytest.mark.timeout(60)
def test_can_player_replays_a_recording_onto_a_bus(tmp_path: Path, monkeypatch):
    _require_plugin()
    from can import player

    sent = _odd_frames()
    path = tmp_path / "replay.mcap"
    with Recorder(path, DB) as rec:
        for msg in sent:
            rec.record_frame(msg)
    channel = f"play-{uuid.uuid4().hex}"
    monkeypatch.setattr(sys, "argv", ["can.player", "-i", "virtual", "-c", channel,
                                      "--ignore-timestamps", "--error-frames", str(path)])
    with can.Bus(interface="virtual", channel=channel) as rx_bus:
        player.main()
        got = []
        while (msg := rx_bus.recv(timeout=0.5)) is not None:
            got.append(msg)
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == \
        [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in sent]


_SENDER = textwrap.dedent("""
    import sys, time
    import can
    from dbc.codec import Sender, load_database
    tx = Sender(load_database())
    with can.Bus(interface="udp_multicast", channel="239.74.163.2") as bus:
        for i in range(int(sys.argv[1])):
            bus.send(tx.pack("SteeringCommand", {"SteerEnable": 1, "SteerAngleCmd": i * 1e-3}))
            bus.send(can.Message(arbitration_id=0x700 + i % 8, data=bytes([i % 256]) * (i % 9),
                                 is_extended_id=False))
            time.sleep(0.002)
""")


@pytest.mark.bus
@pytest.mark.timeout(60)
def test_python_can_logger_records_udp_multicast_in_a_namespace(netns, tmp_path: Path):
    _require_plugin()
    n = 30
    path = tmp_path / "logged.mcap"
    # --chunk-size-bytes=1 closes a chunk per frame, so the file can be watched while it grows
    logger = netns.popen([sys.executable, "-m", "can.logger", "-i", "udp_multicast",
                          "-c", "239.74.163.2", "-f", str(path), "--chunk-size-bytes=1"],
                         env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    try:
        first = logger.stdout.readline()
        assert first.startswith("Connected to"), first + logger.stderr.read()
        sender = netns.python(_SENDER, str(n), env=_env())
        assert sender.wait(timeout=30) == 0, sender.stderr.read()
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            if sum(1 for _ in iter_frames(path)) >= 2 * n:
                break
            time.sleep(0.05)
        logger.send_signal(signal.SIGINT)
        assert logger.wait(timeout=20) == 0, logger.stderr.read()
    finally:
        logger.kill()
    info = inspect_recording(path)
    assert info.complete, info.problem
    got = list(iter_frames(path))
    assert len(got) == 2 * n
    commands = [m for m in got if m.arbitration_id == DB.spec("SteeringCommand").frame_id]
    others = [m for m in got if m.arbitration_id != DB.spec("SteeringCommand").frame_id]
    assert [(m.arbitration_id, bytes(m.data)) for m in others] == \
        [(0x700 + i % 8, bytes([i % 256]) * (i % 9)) for i in range(n)]
    assert len(commands) == n
    angles = [m.data["SteerAngleCmd"]
              for m in iter_messages(path, [decoded_topic("SteeringCommand")])]
    assert angles == pytest.approx([i * 1e-3 for i in range(n)], abs=2e-5)
    stamps = [m.timestamp for m in got]
    assert stamps == sorted(stamps) and stamps[0] > 1e9  # the kernel's receive time, Unix s
