"""Recorder durability: a recording cut anywhere is read back with a warning, never silently, and
``python -m hil recover`` makes it a complete MCAP file whose messages are an exact prefix of the
original's; bad IN or OUT exit 2 with one line naming them."""

from __future__ import annotations

import io
import logging
import random
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message, Metadata
from mcap.stream_reader import StreamReader, breakup_chunk

from dbc.codec import Sender, load_database
from hil.__main__ import main
from hil.json_schema import object_schema
from hil.mcap_format import FRAMES_TOPIC
from hil.mcap_reader import inspect_recording, iter_frames, iter_messages, read_recording
from hil.mcap_recover import RECOVERY_METADATA, recover_recording
from hil.recorder import Recorder, RecorderConfig

DB = load_database()
STEP_SCHEMA = object_schema("Step", "one step", {"i": {"type": "integer", "description": "step"}})


def _recording(steps: int = 150, compression: str = "auto") -> bytes:
    """Frames that decode and frames that do not, a typed topic and metadata, in small chunks."""
    buf = io.BytesIO()
    tx = Sender(DB)
    with Recorder(buf, DB, config=RecorderConfig(chunk_size_bytes=1500,
                                                 compression=compression)) as rec:
        rec.add_topic("/plant/truth", "Truth", STEP_SCHEMA)
        rec.add_metadata("scenario", {"name": "cut"})
        for i in range(steps):
            rec.record_frame(can.Message(timestamp=i * 1e-3, arbitration_id=0x600 + i % 16,
                                         is_extended_id=False, data=i.to_bytes(4, "little")))
            rec.record_frame(tx.pack("SteeringCommand", {"SteerEnable": 1,
                                                         "SteerAngleCmd": 0.01 * (i % 40)},
                                     timestamp=i * 1e-3))
            rec.write("/plant/truth", i * 1_000_000, {"i": i})
            if i == steps // 2:
                rec.add_metadata("halfway", {"i": str(i)})
    return buf.getvalue()


def _messages(stream: io.BufferedIOBase) -> list[tuple]:
    """Every message in file order as mcap's own seeking reader gives it (needs the summary)."""
    reader = make_reader(stream, validate_crcs=True)
    return [(channel.topic, m.log_time, m.publish_time, m.sequence, m.data)
            for _, channel, m in reader.iter_messages(log_time_order=False)]


def _layout(data: bytes) -> tuple[int, list[tuple[int, int]]]:
    """From mcap's stream reader: the byte where the first metadata record ends (the recorder's
    start: header, schemas, channels), and (the byte where each chunk ends, its messages)."""
    buf = io.BytesIO(data)
    started, ends = None, []
    for record in StreamReader(buf, emit_chunks=True).records:
        if isinstance(record, Metadata) and started is None:
            started = buf.tell()
        if isinstance(record, Chunk):
            ends.append((buf.tell(), sum(isinstance(r, Message) for r in breakup_chunk(record))))
    return started, ends


@pytest.mark.parametrize("compression", ["auto", "none"])
def test_a_recording_cut_at_random_offsets_recovers_to_an_exact_prefix(tmp_path: Path,
                                                                       compression: str):
    data = _recording(compression=compression)
    original = _messages(io.BytesIO(data))
    started, ends = _layout(data)
    assert len(ends) > 10 and sum(n for _, n in ends) == len(original)
    assert started < ends[0][0]  # the recorder's first records come before any chunk
    header_end = 8 + 9 + len(make_reader(io.BytesIO(data)).get_header().library) + 8
    rng = random.Random(16)
    cuts = sorted({header_end, header_end + 1, len(data) - 1, len(data),
                   *(end + d for end, _ in ends[:4] for d in (-1, 0, 1)),
                   *(rng.randrange(header_end, len(data)) for _ in range(60))})
    out = tmp_path / "recovered.mcap"
    for cut in cuts:
        report = recover_recording(io.BytesIO(data[:cut]), out)
        with out.open("rb") as f:
            got = _messages(f)
            f.seek(0)
            summary = make_reader(f).get_summary()
            meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
        # every message of every chunk complete before the cut, and nothing else, in order
        assert report.messages == sum(n for end, n in ends if end <= cut), cut
        assert got == original[: report.messages], cut
        assert summary.statistics.message_count == report.messages, cut
        assert sum(report.messages_by_topic.values()) == report.messages
        # what the recorder made at its start is there once the cut is past it
        if cut >= started:
            assert {c.topic for c in summary.channels.values()} >= {FRAMES_TOPIC,
                                                                    "/plant/truth"}, cut
            assert meta["scenario"] == {"name": "cut"}
        assert report.complete == (cut == len(data)), cut
        assert (report.problem is None) == report.complete and \
            (report.complete or "cut short" in report.problem), (cut, report.problem)
        assert meta[RECOVERY_METADATA]["messages"] == str(report.messages)
        # the recorder's own counts come on close, after the last chunk: all or nothing
        if report.complete:
            assert "recorder" in meta
        if "recorder" in meta:
            assert report.messages == len(original)
        # and the project's reader reads it whole, without a warning
        assert inspect_recording(out).complete


def test_a_cut_before_the_header_ends_has_nothing_to_recover(tmp_path: Path):
    data = _recording(steps=3)
    for cut in (0, 5, 8, 20):
        with pytest.raises(ValueError, match="before the end of its MCAP header"):
            recover_recording(io.BytesIO(data[:cut]), tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()
    assert list(tmp_path.iterdir()) == []  # no temporary file left behind either


def test_reading_a_file_cut_short_warns_instead_of_reading_back_silently(tmp_path: Path,
                                                                          caplog):
    data = _recording()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    whole = tmp_path / "whole.mcap"
    whole.write_bytes(data)
    with caplog.at_level(logging.WARNING, logger="hil.mcap_reader"):
        assert list(iter_frames(empty)) == []
        assert len(caplog.records) == 1
        assert f"{empty} ends at byte 0, before the end of its MCAP header" in caplog.text
        assert "read 0 messages" in caplog.text
        caplog.clear()
        n = sum(1 for _ in iter_frames(cut))
        assert n > 0 and len(caplog.records) == 1
        assert str(cut) in caplog.text and "cut short" in caplog.text
        assert f"read {n} messages of {FRAMES_TOPIC}" in caplog.text
        assert "python -m hil recover" in caplog.text
        caplog.clear()
        messages, info = read_recording(cut)
        assert not info.complete and f"read {len(messages)} messages up to" in caplog.text
        caplog.clear()
        assert not inspect_recording(cut).complete  # says so itself: no warning
        assert list(iter_messages(whole)) and read_recording(whole)[1].complete
        assert caplog.records == []


def test_a_recorder_on_an_unbuffered_stream_writes_in_order_and_leaves_it_open(tmp_path: Path):
    path = tmp_path / "raw.mcap"
    with path.open("wb", buffering=0) as raw:
        with Recorder(raw, DB) as rec:
            assert inspect_recording(path).problem.endswith("cut short")  # header, schemas
            rec.record_frame(can.Message(timestamp=1.0, arbitration_id=0x7FF))
        assert not raw.closed
        assert inspect_recording(path).complete
    assert [m.arbitration_id for m in iter_frames(path)] == [0x7FF]


# ---------------------------------------------------------------------------------------------
# python -m hil recover


def test_hil_recover_says_how_many_messages_it_kept(tmp_path: Path, capsys):
    data = _recording()
    src = tmp_path / "killed.mcap"
    src.write_bytes(data[: 2 * len(data) // 3])
    out = tmp_path / "recovered.mcap"
    assert main(["recover", str(src), str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    with out.open("rb") as f:
        kept = len(_messages(f))
    assert 0 < kept < len(_messages(io.BytesIO(data)))
    assert len(lines) == 2 and str(src) in lines[0] and "cut short" in lines[0], lines
    assert lines[1].startswith(f"kept {kept} messages (") and str(out) in lines[1], lines
    assert f"{FRAMES_TOPIC} {sum(1 for _ in iter_frames(out))}, " in lines[1], lines
    src.write_bytes(data)
    assert main(["recover", str(src), str(out)]) == 0  # a complete file is copied, OUT replaced
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"{src}: complete, with its footer"
    with out.open("rb") as f:
        assert _messages(f) == _messages(io.BytesIO(data))


@pytest.mark.parametrize(("case", "names"), [
    ("missing", "IN"), ("not_mcap", "IN"), ("empty", "IN"), ("directory_in", "IN"),
    ("unwritable", "OUT"), ("no_such_dir", "OUT"), ("directory_out", "OUT"), ("same", "OUT"),
])
def test_hil_recover_bad_arguments_exit_2_with_one_line_naming_them(tmp_path: Path, capsys,
                                                                    case: str, names: str):
    good = tmp_path / "good.mcap"
    good.write_bytes(_recording(steps=5)[:-100])
    src, out = good, tmp_path / "out.mcap"
    if case == "missing":
        src = tmp_path / "nosuch.mcap"
    elif case == "not_mcap":
        src = tmp_path / "frames.csv"
        src.write_text("date,id,data\n" * 10)
    elif case == "empty":
        src = tmp_path / "empty.mcap"
        src.write_bytes(b"")
    elif case == "directory_in":
        src = tmp_path
    elif case == "unwritable":
        out = Path("/proc/recovered.mcap")
    elif case == "no_such_dir":
        out = tmp_path / "nosuch" / "out.mcap"
    elif case == "directory_out":
        out = tmp_path
    else:
        out = good
    before = good.read_bytes()
    code = main(["recover", str(src), str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith(f"error: {names} ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    assert good.read_bytes() == before and not (tmp_path / "out.mcap").exists()
