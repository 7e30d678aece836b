"""The reader of a HIL run's MCAP recording (the one :class:`hil.recorder.Recorder` writes).

:func:`iter_messages`, :func:`iter_frames`, :func:`inspect_recording` and :func:`read_recording`
read the file front to back (layout: :mod:`hil.mcap_format`) and stop where a killed recorder
cut it, returning every complete chunk. A file cut short is never read back as if it were whole:
:func:`iter_messages`, :func:`iter_frames` and :func:`read_recording` log a warning (logger
``hil.mcap_reader``) naming the file, where it ends and how many messages were read (with
``strict``, the iterators raise :class:`TruncatedRecordingError` instead), and
:func:`inspect_recording` says so in ``complete`` and ``problem``. ``python -m hil recover IN
OUT`` (:mod:`hil.mcap_recover`) turns such a file into a complete one.

Times: with ``clock="run"`` (the default) a lockstep run's log times are read on the run's own
clock, less the origin its ``clock`` metadata names (:mod:`hil.mcap_format`); ``"recorded"``
reads them as written. A recording without that record (a real-time run's) reads the same
either way.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import can
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.records import Attachment, Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from hil.mcap_format import CLOCK_METADATA, FRAMES_TOPIC, MESSAGE_ENCODING, frame_from_json

_log = logging.getLogger(__name__)

CLOCKS = ("run", "recorded")

#: the records a :class:`RecordScan` yields: what a recording holds besides its indexes
ScannedRecord = Header | Schema | Channel | Message | Metadata | Attachment


class TruncatedRecordingError(ValueError):
    """A recording ended before its footer (the recorder was killed) or is corrupt."""


@dataclass(frozen=True)
class TopicMessage:
    """One message read back: topic, log time (ns) and the decoded JSON object."""

    topic: str
    log_time_ns: int
    data: dict[str, Any]


@dataclass(frozen=True)
class RecordingInfo:
    """What one pass over a recording found.

    complete: the file ends with its footer (the recorder was closed).
    problem: why reading stopped before the footer (cut short, corrupt record), else None.
    message_counts: messages read per topic.
    metadata: the metadata records by name.
    schemas: the JSON schema of each JSON topic.
    start_ns, end_ns: first and last log time read (None when no message was read).
    """

    complete: bool
    problem: str | None
    message_counts: Mapping[str, int]
    metadata: Mapping[str, Mapping[str, str]]
    schemas: Mapping[str, Mapping[str, Any]]
    start_ns: int | None
    end_ns: int | None


class RecordScan:
    """One front-to-back pass over an MCAP file that stops without raising where it was cut.

    Iterate :meth:`records` (the header, schemas, channels, messages, metadata and attachments
    in file order, a chunk's records once the whole chunk has been read and its CRC checked);
    afterwards ``complete`` and ``problem`` say how the pass ended and ``header`` is the header
    record (None if the file ends before it). Only a file that does not start as an MCAP file
    raises (ValueError).
    """

    def __init__(self, source: str | Path | IO[bytes]) -> None:
        self._source = source
        self.complete = False
        self.problem: str | None = None
        self.header: Header | None = None

    @property
    def name(self) -> str:
        """The file's name in messages (``the stream`` for a stream)."""
        return str(self._source) if isinstance(self._source, str | Path) else "the stream"

    def records(self) -> Iterator[ScannedRecord]:
        if isinstance(self._source, str | Path):
            with Path(self._source).open("rb") as stream:
                yield from self._records(stream)
        else:
            yield from self._records(self._source)

    def _records(self, stream: IO[bytes]) -> Iterator[ScannedRecord]:
        name = self.name
        reader = StreamReader(_WholeReads(stream), validate_crcs=True)
        started = False
        end = _position(stream)  # where the last complete record ends
        try:
            for record in reader.records:
                started = True
                end = _position(stream)
                if isinstance(record, Header):
                    self.header = record
                if isinstance(record, ScannedRecord):
                    yield record
                elif isinstance(record, Footer):
                    self.complete = True
        except InvalidMagic as exc:
            if not started:
                raise ValueError(f"{name} is not an MCAP file ({exc})") from None
            self.problem = f"bad closing magic after the footer: {exc}"
            self.complete = False
        except EndOfFile:
            self.complete = False
            if self.header is None:
                self.problem = (f"{name} ends at byte {_position(stream)}, before the end of "
                                f"its MCAP header: cut short (by a recorder killed as it "
                                f"started?), no schema, channel or message")
            elif _position(stream) == end:
                self.problem = (f"{name} ends at byte {end}, after a complete record but "
                                f"before its summary and footer: cut short")
            else:
                self.problem = (f"{name} ends inside a record at byte {_position(stream)} (the "
                                f"last complete record ends at byte {end}): cut short")
        except (McapError, ValueError) as exc:
            self.complete = False
            self.problem = f"{name}: corrupt record before byte {_position(stream)}: {exc}"


class _WholeReads:
    """A byte stream whose ``read(n)`` returns ``n`` bytes or raises :class:`EndOfFile`.

    mcap's stream reader reads each field with one ``read`` and accepts a short string or
    payload; behind this a record cut by a kill ends the scan instead of reading back short.
    """

    def __init__(self, stream: IO[bytes]) -> None:
        self._stream = stream

    def read(self, size: int = -1) -> bytes:
        if size < 0:
            return self._stream.read()
        data = self._stream.read(size)
        if len(data) == size:
            return data
        parts = [data]
        missing = size - len(data)
        while missing > 0:
            more = self._stream.read(missing)
            if not more:
                raise EndOfFile()
            parts.append(more)
            missing -= len(more)
        return b"".join(parts)

    def tell(self) -> int:
        return self._stream.tell()


def _position(stream: IO[bytes]) -> str:
    try:
        return str(stream.tell())
    except (OSError, ValueError):
        return "?"


def _origin_ns(record: Metadata) -> int:
    """The run clock's origin a ``clock`` metadata record names [ns]."""
    text = record.metadata.get("origin_ns", "")
    if not text.isdigit():
        raise ValueError(f"corrupt recording: its {CLOCK_METADATA} metadata has origin_ns = "
                         f"{text[:40]!r}, not a whole number of ns")
    return int(text)


def _iter_json(source: str | Path | IO[bytes], topics: Iterable[str] | None,
               strict: bool, info: dict[str, Any] | None = None, warn: bool = True,
               clock: str = "run") -> Iterator[TopicMessage]:
    """The JSON messages; a file cut short raises with ``strict``, else is logged if ``warn``;
    times on ``clock`` (module docstring)."""
    if clock not in CLOCKS:
        raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
    wanted = None if topics is None else set(topics)
    scan = RecordScan(source)
    read = 0
    origin = 0
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    for record in scan.records():
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Metadata):
            if info is not None:
                info["metadata"][record.name] = dict(record.metadata)
            if record.name == CLOCK_METADATA and clock == "run":
                origin = _origin_ns(record)
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                raise ValueError(f"corrupt recording: a message on channel "
                                 f"{record.channel_id}, which no channel record defines")
            if channel.message_encoding != MESSAGE_ENCODING:
                continue
            if wanted is not None and channel.topic not in wanted:
                continue
            try:
                data = json.loads(record.data)
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise ValueError(f"{channel.topic} at {record.log_time} ns: not JSON: "
                                 f"{exc}") from None
            if info is not None:
                schema = schemas.get(channel.schema_id)
                if schema is not None and channel.topic not in info["schemas"]:
                    info["schemas"][channel.topic] = json.loads(schema.data)
            read += 1
            yield TopicMessage(channel.topic, max(record.log_time - origin, 0), data)
    if info is not None:
        info["complete"], info["problem"] = scan.complete, scan.problem
    if scan.complete:
        return
    problem = scan.problem or f"{scan.name} has no footer"
    if strict:
        raise TruncatedRecordingError(problem)
    if warn:
        _log.warning("%s: read %d messages%s up to there, not a whole recording (python -m hil "
                     "recover IN OUT rewrites them as a complete file)", problem, read,
                     "" if wanted is None else f" of {', '.join(sorted(wanted))}")


def iter_messages(source: str | Path | IO[bytes], topics: Iterable[str] | None = None, *,
                  strict: bool = False, clock: str = "run") -> Iterator[TopicMessage]:
    """The JSON messages of a recording in file order, optionally only ``topics``, their log
    times on ``clock`` (module docstring).

    A file cut short (the recorder killed) yields every complete chunk and stops, logging a
    warning; with ``strict`` it raises :class:`TruncatedRecordingError` there instead. Channels
    not JSON-encoded are skipped. Raises ValueError for a file that is not MCAP.
    """
    return _iter_json(source, topics, strict, clock=clock)


def iter_frames(source: str | Path | IO[bytes], *, strict: bool = False, clock: str = "run"
                ) -> Iterator[can.Message]:
    """The frames of ``/can/frames`` as :class:`can.Message` (time stamp in s on ``clock``), in
    file order.

    Same truncation behaviour as :func:`iter_messages`.
    """
    for m in _iter_json(source, (FRAMES_TOPIC,), strict, clock=clock):
        yield frame_from_json(m.data, m.log_time_ns)


def inspect_recording(source: str | Path | IO[bytes], *, clock: str = "run") -> RecordingInfo:
    """Read a whole recording once: whether it is complete, counts, metadata, schemas.

    A file cut short is not logged: ``complete`` and ``problem`` say so."""
    return _read(source, None, keep=False, clock=clock)[1]


def read_recording(source: str | Path | IO[bytes], topics: Iterable[str] | None = None, *,
                   clock: str = "run") -> tuple[list[TopicMessage], RecordingInfo]:
    """One pass over a recording: the messages of ``topics`` (all if None) in file order, and
    what :func:`inspect_recording` finds (its counts are of those topics). A file cut short
    reads up to the cut (``complete`` False, ``problem`` says where) and logs a warning."""
    return _read(source, topics, keep=True, clock=clock)


def _read(source: str | Path | IO[bytes], topics: Iterable[str] | None, keep: bool,
          clock: str = "run") -> tuple[list[TopicMessage], RecordingInfo]:
    info: dict[str, Any] = {"metadata": {}, "schemas": {}}
    counts: dict[str, int] = {}
    kept: list[TopicMessage] = []
    start: int | None = None
    end: int | None = None
    for m in _iter_json(source, topics, False, info, warn=keep, clock=clock):
        counts[m.topic] = counts.get(m.topic, 0) + 1
        start = m.log_time_ns if start is None else min(start, m.log_time_ns)
        end = m.log_time_ns if end is None else max(end, m.log_time_ns)
        if keep:
            kept.append(m)
    return kept, RecordingInfo(complete=info["complete"], problem=info["problem"],
                               message_counts=counts, metadata=info["metadata"],
                               schemas=info["schemas"], start_ns=start, end_ns=end)
