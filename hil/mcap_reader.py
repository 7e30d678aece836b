"""The reader of a HIL run's MCAP recording (the one :class:`hil.recorder.Recorder` writes).

:func:`iter_messages`, :func:`iter_frames`, :func:`inspect_recording` and :func:`read_recording`
read the file front to back (layout: :mod:`hil.mcap_format`) and stop quietly where a killed
recorder cut it, returning every complete chunk.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import can
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from hil.mcap_format import FRAMES_TOPIC, MESSAGE_ENCODING, frame_from_json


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


class _Scan:
    """One front-to-back pass over an MCAP file that stops without raising where it was cut.

    Iterate :meth:`records`; afterwards ``complete`` and ``problem`` say how the pass ended.
    Only a file that does not start as an MCAP file raises (ValueError).
    """

    def __init__(self, source: str | Path | IO[bytes]) -> None:
        self._source = source
        self.complete = False
        self.problem: str | None = None

    def records(self) -> Iterator[Schema | Channel | Message | Metadata]:
        if isinstance(self._source, str | Path):
            with Path(self._source).open("rb") as stream:
                yield from self._records(stream, str(self._source))
        else:
            yield from self._records(self._source, "the stream")

    def _records(self, stream: IO[bytes], name: str) -> Iterator[Schema | Channel | Message
                                                                  | Metadata]:
        reader = StreamReader(_WholeReads(stream), validate_crcs=True)
        started = False
        try:
            for record in reader.records:
                started = True
                if isinstance(record, Schema | Channel | Message | Metadata):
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
            self.problem = f"{name} ends inside a record at byte {_position(stream)}: cut short"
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


def _iter_json(source: str | Path | IO[bytes], topics: Iterable[str] | None,
               strict: bool, info: dict[str, Any] | None = None) -> Iterator[TopicMessage]:
    wanted = None if topics is None else set(topics)
    scan = _Scan(source)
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
        else:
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
            yield TopicMessage(channel.topic, record.log_time, data)
    if info is not None:
        info["complete"], info["problem"] = scan.complete, scan.problem
    if strict and not scan.complete:
        raise TruncatedRecordingError(scan.problem or "the recording has no footer")


def iter_messages(source: str | Path | IO[bytes], topics: Iterable[str] | None = None, *,
                  strict: bool = False) -> Iterator[TopicMessage]:
    """The JSON messages of a recording in file order, optionally only ``topics``.

    A file cut short (the recorder killed) yields every complete chunk and stops; with
    ``strict`` it then raises :class:`TruncatedRecordingError`. Channels not JSON-encoded are
    skipped. Raises ValueError for a file that is not MCAP.
    """
    return _iter_json(source, topics, strict)


def iter_frames(source: str | Path | IO[bytes], *, strict: bool = False
                ) -> Iterator[can.Message]:
    """The frames of ``/can/frames`` as :class:`can.Message` (time stamp in s), in file order.

    Same truncation behaviour as :func:`iter_messages`.
    """
    for m in _iter_json(source, (FRAMES_TOPIC,), strict):
        yield frame_from_json(m.data, m.log_time_ns)


def inspect_recording(source: str | Path | IO[bytes]) -> RecordingInfo:
    """Read a whole recording once: whether it is complete, counts, metadata, schemas."""
    return _read(source, None, keep=False)[1]


def read_recording(source: str | Path | IO[bytes], topics: Iterable[str] | None = None
                   ) -> tuple[list[TopicMessage], RecordingInfo]:
    """One pass over a recording: the messages of ``topics`` (all if None) in file order, and
    what :func:`inspect_recording` finds (its counts are of those topics). A file cut short
    reads up to the cut (``complete`` False, ``problem`` says where)."""
    return _read(source, topics, keep=True)


def _read(source: str | Path | IO[bytes], topics: Iterable[str] | None, keep: bool
          ) -> tuple[list[TopicMessage], RecordingInfo]:
    info: dict[str, Any] = {"metadata": {}, "schemas": {}}
    counts: dict[str, int] = {}
    kept: list[TopicMessage] = []
    start: int | None = None
    end: int | None = None
    for m in _iter_json(source, topics, False, info):
        counts[m.topic] = counts.get(m.topic, 0) + 1
        start = m.log_time_ns if start is None else min(start, m.log_time_ns)
        end = m.log_time_ns if end is None else max(end, m.log_time_ns)
        if keep:
            kept.append(m)
    return kept, RecordingInfo(complete=info["complete"], problem=info["problem"],
                               message_counts=counts, metadata=info["metadata"],
                               schemas=info["schemas"], start_ns=start, end_ns=end)
