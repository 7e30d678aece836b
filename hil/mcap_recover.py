"""A recording cut short made whole again: ``python -m hil recover IN OUT``.

A recorder killed mid-run (:mod:`hil.recorder`) leaves a file that ends in the middle of its data
section: no summary, no footer, so mcap's seeking reader (:func:`mcap.reader.make_reader`) and
tools that want the summary refuse it, while a stream reader reads it up to the cut.
:func:`recover_recording` reads it front to back (:class:`hil.mcap_reader.RecordScan`, which
checks each chunk's CRC and stops at the first incomplete or corrupt record) and writes every
complete record into a new file with mcap's own writer, which adds the summary (schemas,
channels, statistics, chunk, message and metadata indexes) and the footer: the header's profile,
every schema and channel, the messages in file order, the metadata records and attachments.

The output's messages are exactly the input's up to its last complete chunk, in the same order,
with the same topics, times, sequence numbers and bytes; a chunk cut by the kill is dropped
whole. Schema and channel ids are renumbered in the order they first appear. The output gets
one more metadata record, ``recovery``: the input's name, whether it was complete, where it was
cut and how many messages were kept. A complete input is copied the same way.
"""

from __future__ import annotations

import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import LIBRARY_IDENTIFIER, Writer

from hil.mcap_reader import RecordScan
from hil.recorder import RecorderConfig, available_compression

RECOVERY_METADATA = "recovery"


@dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover_recording` kept.

    complete: the input ended with its footer (nothing was lost).
    problem: where and why the input's reading stopped before the footer, else None.
    messages: messages written; messages_by_topic: the same per topic.
    metadata: the input's metadata records written (``recovery`` not counted).
    attachments: attachments written.
    """

    complete: bool
    problem: str | None
    messages: int
    messages_by_topic: Mapping[str, int]
    metadata: int
    attachments: int


class _Copy:
    """The input's records into an mcap writer, schema and channel ids mapped."""

    def __init__(self, writer: Writer) -> None:
        self._writer = writer
        self._schemas: dict[int, int] = {0: 0}
        self._channels: dict[int, tuple[int, str]] = {}
        self.by_topic: dict[str, int] = {}
        self.metadata = 0
        self.attachments = 0

    def add(self, record: Schema | Channel | Message | Metadata | Attachment) -> str | None:
        """Copy one record; returns why the copy must stop there (a corrupt file), else None."""
        w = self._writer
        if isinstance(record, Schema):
            if record.id not in self._schemas:
                self._schemas[record.id] = w.register_schema(record.name, record.encoding,
                                                             record.data)
        elif isinstance(record, Channel):
            if record.id not in self._channels:
                schema_id = self._schemas.get(record.schema_id)
                if schema_id is None:
                    return (f"channel {record.id} ({record.topic}) names schema "
                            f"{record.schema_id}, which no schema record before it defines")
                self._channels[record.id] = (w.register_channel(
                    record.topic, record.message_encoding, schema_id, dict(record.metadata)),
                    record.topic)
        elif isinstance(record, Message):
            channel = self._channels.get(record.channel_id)
            if channel is None:
                return (f"a message at {record.log_time} ns on channel {record.channel_id}, "
                        f"which no channel record before it defines")
            w.add_message(channel[0], log_time=record.log_time, data=record.data,
                          publish_time=record.publish_time, sequence=record.sequence)
            self.by_topic[channel[1]] = self.by_topic.get(channel[1], 0) + 1
        elif isinstance(record, Metadata):
            w.add_metadata(record.name, dict(record.metadata))
            self.metadata += 1
        else:
            w.add_attachment(record.create_time, record.log_time, record.name,
                             record.media_type, record.data)
            self.attachments += 1
        return None


def recover_recording(source: str | Path | IO[bytes], out: str | Path) -> RecoveryReport:
    """Write every complete record of the MCAP file ``source`` (cut short or not) to ``out``,
    a complete MCAP file with its summary, and say what was kept.

    ``out`` is written to a temporary file beside it and renamed into place at the end, so it
    is never left half written. Raises ValueError for a source that is not an MCAP file or ends
    before its header (nothing to recover), OSError if a file cannot be read or written.
    """
    out = Path(out)
    scan = RecordScan(source)
    records = scan.records()
    first = next(records, None)  # the header, or nothing: the file is refused before OUT exists
    if not isinstance(first, Header):
        raise ValueError(scan.problem or f"{scan.name} does not start with an MCAP header")
    tmp = out.with_name(f".{out.name}.{uuid.uuid4().hex}.tmp")
    try:
        with tmp.open("xb") as stream:
            writer = Writer(stream, chunk_size=RecorderConfig().chunk_size_bytes,
                            compression=available_compression("auto"))
            writer.start(profile=first.profile,
                         library=f"{first.library}; recovered by tubesteer hil.mcap_recover, "
                                 f"{LIBRARY_IDENTIFIER}")
            copy = _Copy(writer)
            problem = None
            for record in records:
                if isinstance(record, Header):
                    continue
                problem = copy.add(record)
                if problem is not None:
                    problem = f"{scan.name}: corrupt: {problem}"
                    records.close()
                    break
            problem = problem or scan.problem
            complete = scan.complete and problem is None
            kept = sum(copy.by_topic.values())
            writer.add_metadata(RECOVERY_METADATA, {
                "source": scan.name, "complete": "true" if complete else "false",
                "problem": problem or "", "messages": str(kept)})
            writer.finish()
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return RecoveryReport(complete=complete, problem=problem, messages=kept,
                          messages_by_topic=dict(copy.by_topic), metadata=copy.metadata,
                          attachments=copy.attachments)
