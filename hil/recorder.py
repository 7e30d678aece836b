"""The writer of a HIL run's MCAP recording (:class:`Recorder`); layout: :mod:`hil.mcap_format`.

Every CAN frame goes to ``/can/frames`` and, when it decodes, to ``/can/decoded/<MessageName>``;
the harness adds its own typed topics (checked with :mod:`hil.json_schema`) and metadata records;
on close the recorder adds one metadata record named ``recorder`` with its own counts.

Durability: the file is a readable MCAP prefix from the first moment. The header and every
schema and channel go to the operating system as they are made, before any message on them:
the writer (:class:`mcap.writer.Writer`) puts schema and channel records only into the open chunk
(and the summary), so the recorder also writes each pair as records of its own outside the
chunks, the way the MCAP spec allows (a reader sees the same record twice, the same id and
content). Metadata records are handed over as they are written too. A recorder killed right
after it started therefore leaves a file with its header, schemas, channels and metadata and no
message, not an empty file.

Messages are grouped in chunks (zstd-compressed when ``zstandard`` is installed, else lz4, else
none). The recorder closes the open chunk once it holds ``chunk_size_bytes`` of uncompressed
message records (default 128 KiB) or once its first message is ``flush_interval_s`` old
(default 1 s, checked at each write), and hands a closed chunk to the operating system at once
(:meth:`mcap.writer.Writer.flush`). A process killed with SIGKILL therefore loses at most the
open chunk: the HIL's bus traffic (420 frames/s, about 160 kB/s of records uncompressed, 26 kB/s
of file with zstd) fills a chunk in about 0.8 s of bus time. The summary (statistics, chunk and
message indexes) is written on close. The reader (:mod:`hil.mcap_reader`) reads a file cut short
front to back up to the cut, returning every complete chunk and logging a warning;
``python -m hil recover IN OUT`` (:mod:`hil.mcap_recover`) rewrites that prefix as a complete
MCAP file with its summary.
"""

from __future__ import annotations

import importlib.util
import io
import json
import logging
import math
import numbers
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import IO, Any

import can
from mcap.data_stream import RecordBuilder
from mcap.records import Channel, Schema
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from dbc.codec import COUNTER_SIGNAL, Rejected, VehicleDatabase
from hil.json_schema import check_schema, conform
from hil.mcap_format import (
    CLOCK_METADATA,
    FRAME_SCHEMA,
    FRAME_SCHEMA_NAME,
    FRAMES_TOPIC,
    MAX_LOG_TIME_NS,
    MESSAGE_ENCODING,
    RECORDER_METADATA,
    RESERVED_TOPIC_PREFIX,
    SCHEMA_ENCODING,
    decoded_schema,
    decoded_topic,
    frame_to_json,
    seconds_to_ns,
)

_log = logging.getLogger(__name__)

# Opcode, record length, channel id, sequence, log time, publish time: what an MCAP message
# record adds to its payload, so that chunk_size_bytes counts what the chunk really holds.
_MESSAGE_RECORD_OVERHEAD_BYTES = 1 + 8 + 2 + 4 + 8 + 8
_SEQUENCE_MODULUS = 2**32
_COMPRESSIONS = ("auto", "zstd", "lz4", "none")


def available_compression(name: str) -> CompressionType:
    """The chunk compression ``name`` ("auto", "zstd", "lz4", "none") stands for here; raises
    ValueError when its package is not installed."""
    have_zstd = importlib.util.find_spec("zstandard") is not None
    have_lz4 = importlib.util.find_spec("lz4") is not None
    if name == "auto":
        if have_zstd:
            return CompressionType.ZSTD
        return CompressionType.LZ4 if have_lz4 else CompressionType.NONE
    if name == "zstd" and not have_zstd:
        raise ValueError("compression 'zstd' needs the zstandard package")
    if name == "lz4" and not have_lz4:
        raise ValueError("compression 'lz4' needs the lz4 package")
    return {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE}[name]


#: the message, and the metadata record, that say which controller is on the bus
CONTROLLER_INFO = "ControllerInfo"


def controller_info_metadata(values: Mapping[str, float]) -> dict[str, str]:
    """A ControllerInfo frame's values as MCAP metadata (strings): the software version, the
    profile, shadow mode, and the DBC's and the configuration's hash prefixes (hex)."""
    return {"version": f"{int(values['SwVersionMajor'])}.{int(values['SwVersionMinor'])}."
                       f"{int(values['SwVersionPatch'])}",
            "profile": "tubesteer" if int(values["Profile"]) == 1 else "paper",
            "shadow": "true" if int(values["Shadow"]) else "false",
            "dbc_hash": f"{int(values['DbcHash']):04x}",
            "config_hash": f"{int(values['ConfigHash']):04x}"}


@dataclass(frozen=True)
class RecorderConfig:
    """How the recorder chunks and compresses.

    chunk_size_bytes: uncompressed message-record bytes after which the open chunk is closed
        and handed to the OS; what a SIGKILL can lose at most.
    flush_interval_s: wall-clock age (s) of the open chunk's first message after which the
        chunk is closed at the next write, so a slow bus also loses little.
    compression: "auto" (zstd, else lz4, else none), "zstd", "lz4" or "none".
    """

    chunk_size_bytes: int = 128 * 1024
    flush_interval_s: float = 1.0
    compression: str = "auto"

    def __post_init__(self) -> None:
        if isinstance(self.chunk_size_bytes, bool) or not isinstance(self.chunk_size_bytes, int) \
                or self.chunk_size_bytes < 1:
            raise ValueError(f"chunk_size_bytes = {self.chunk_size_bytes!r} must be an integer "
                             f">= 1")
        if isinstance(self.flush_interval_s, bool) \
                or not isinstance(self.flush_interval_s, int | float) \
                or not self.flush_interval_s > 0 or not math.isfinite(self.flush_interval_s):
            raise ValueError(f"flush_interval_s = {self.flush_interval_s!r} must be a finite "
                             f"number of seconds > 0")
        if self.compression not in _COMPRESSIONS:
            raise ValueError(f"compression = {self.compression!r} must be one of "
                             f"{', '.join(_COMPRESSIONS)}")
        available_compression(self.compression)


@dataclass(frozen=True)
class RecorderStats:
    """What the recorder has seen and written so far.

    frames_seen: frames handed to the recorder.
    frames_recorded: frames written to ``/can/frames``; equal to ``frames_seen`` unless
        ``frames_lost`` says otherwise.
    frames_decoded: frames also written to a ``/can/decoded/...`` topic.
    frames_undecoded: frames only on ``/can/frames``, by :class:`dbc.codec.RejectReason` value
        (``"no_dbc"`` when the recorder has no DBC).
    frames_bad_timestamp: frames whose time stamp MCAP cannot hold (negative, NaN, ...),
        recorded at the log time of the frame before them.
    frames_lost: frames that could not be written (I/O error, or arrived after close).
    frames_flushed: frames in closed chunks, already handed to the OS.
    messages_by_topic: messages written per topic (all topics).
    chunks_closed: chunks the recorder closed.
    """

    frames_seen: int
    frames_recorded: int
    frames_decoded: int
    frames_undecoded: Mapping[str, int]
    frames_bad_timestamp: int
    frames_lost: int
    frames_flushed: int
    messages_by_topic: Mapping[str, int]
    chunks_closed: int


@dataclass
class _Topic:
    channel_id: int
    schema: Mapping[str, Any] | None
    count: int = 0


@dataclass
class _Counts:
    frames_seen: int = 0
    frames_recorded: int = 0
    frames_decoded: int = 0
    frames_undecoded: dict[str, int] = field(default_factory=dict)
    frames_bad_timestamp: int = 0
    frames_lost: int = 0
    frames_flushed: int = 0
    chunks_closed: int = 0


def _library_identifier() -> str:
    try:
        ours = f"tubesteer/{importlib_metadata.version('tubesteer')}"
    except importlib_metadata.PackageNotFoundError:
        ours = "tubesteer"
    return f"{ours} hil.recorder; {LIBRARY_IDENTIFIER}"


class Recorder(can.Listener):
    """Writes a HIL run to one MCAP file; thread-safe.

    A :class:`can.Listener`: hand it to a :class:`can.Notifier` (or call
    :meth:`record_frame`) and every frame goes to ``/can/frames`` and, when it decodes, to
    ``/can/decoded/<MessageName>``. The harness adds its own topics with :meth:`add_topic` and
    :meth:`write`, and metadata with :meth:`add_metadata`. Close it (:meth:`close`, ``stop`` or
    ``with``) to write the summary.

    ``output`` is a path (the file is created) or a binary stream (flushed on close, left open).
    ``db`` decodes frames; ``None`` records frames only. ``clock`` (s, monotonic) times
    ``flush_interval_s``. ``time_origin_ns``: for frames and messages stamped by a run clock of
    their own (from 0 s), the wall-clock time [ns since the epoch] that clock started at: every
    log time is written as the stamp plus it, and the ``clock`` metadata record says so
    (:mod:`hil.mcap_format`); 0 writes the stamps as they are.
    """

    def __init__(self, output: str | Path | IO[bytes], db: VehicleDatabase | None = None, *,
                 config: RecorderConfig | None = None,
                 clock: Callable[[], float] = time.monotonic, time_origin_ns: int = 0) -> None:
        if isinstance(time_origin_ns, bool) or not isinstance(time_origin_ns, numbers.Integral) \
                or not 0 <= time_origin_ns <= MAX_LOG_TIME_NS // 2:
            raise ValueError(f"time_origin_ns = {time_origin_ns!r} must be an integer in "
                             f"[0, 2**63) ns")
        self._origin_ns = int(time_origin_ns)
        self._config = config or RecorderConfig()
        self._db = db
        self._clock = clock
        self._lock = threading.Lock()
        self._wrapped_raw = False
        if isinstance(output, str | Path):
            self._stream: IO[bytes] = Path(output).open("wb")  # noqa: SIM115 (closed in close)
            self._owns_stream = True
        else:
            # an unbuffered stream gets one buffer, ours: the writer would otherwise wrap it in
            # its own, and the records written outside chunks (below) would overtake its bytes
            self._stream = output
            if isinstance(output, io.RawIOBase):
                self._stream = io.BufferedWriter(output)
                self._wrapped_raw = True
            self._owns_stream = False
        # The recorder closes chunks itself (below); the writer's own size trigger is a backstop
        # set beyond it so that every chunk is closed through flush() and reaches the OS at once.
        self._writer = Writer(self._stream, chunk_size=2 * self._config.chunk_size_bytes,
                              compression=available_compression(self._config.compression))
        self._writer.start(profile="", library=_library_identifier())
        self._topics: dict[str, _Topic] = {}
        self._metadata_names: set[str] = set()
        self._counts = _Counts()
        self._open_chunk_bytes = 0
        self._open_chunk_frames = 0
        self._open_chunk_since: float | None = None
        self._last_frame_ns = 0
        self._closed = False
        self._warned_lost = False
        self._topics[FRAMES_TOPIC] = _Topic(self._register(
            FRAMES_TOPIC, FRAME_SCHEMA_NAME, json.dumps(FRAME_SCHEMA).encode()), None)
        if self._origin_ns:
            # before any message, so that a reader streaming the file knows it in time
            self._metadata_names.add(CLOCK_METADATA)
            self._writer.add_metadata(CLOCK_METADATA, {"origin_ns": str(self._origin_ns)})
            self._stream.flush()

    # -- frames ------------------------------------------------------------------------------

    def on_message_received(self, msg: can.Message) -> None:
        """Listener entry: records the frame and never raises (a failure is counted, logged)."""
        try:
            self.record_frame(msg)
        except (OSError, RuntimeError, ValueError) as exc:
            with self._lock:
                self._counts.frames_lost += 1
                first = not self._warned_lost
                self._warned_lost = True
            if first:
                _log.error("recorder lost a frame (further losses are only counted): %s", exc)

    def record_frame(self, msg: can.Message) -> None:
        """Write one frame; raises RuntimeError once closed, OSError if the file fails."""
        with self._lock:
            self._require_open()
            self._counts.frames_seen += 1
            try:
                log_ns = seconds_to_ns(msg.timestamp)
            except (TypeError, ValueError):
                log_ns = self._last_frame_ns
                self._counts.frames_bad_timestamp += 1
            self._last_frame_ns = log_ns
            self._add(self._topics[FRAMES_TOPIC], log_ns, _dumps(frame_to_json(msg)))
            self._counts.frames_recorded += 1
            self._open_chunk_frames += 1
            self._record_decoded(msg, log_ns)
            self._maybe_close_chunk()

    def _record_decoded(self, msg: can.Message, log_ns: int) -> None:
        if self._db is None:
            self._count_undecoded("no_dbc")
            return
        result = self._db.decode(msg)
        if isinstance(result, Rejected):
            self._count_undecoded(result.reason.value)
            return
        spec, values, counter = result
        topic = self._topics.get(decoded_topic(spec.name))
        if topic is None:
            topic = _Topic(self._register(
                decoded_topic(spec.name), f"tubesteer.decoded.{spec.name}",
                json.dumps(decoded_schema(spec)).encode(),
                {"frame_id": f"0x{spec.frame_id:03X}"}), None)
            self._topics[decoded_topic(spec.name)] = topic
        self._add(topic, log_ns, _dumps({**values, COUNTER_SIGNAL: counter}))
        self._counts.frames_decoded += 1
        if spec.name == CONTROLLER_INFO and CONTROLLER_INFO not in self._metadata_names:
            # which controller the recording heard: the first ControllerInfo, as metadata
            self._metadata_names.add(CONTROLLER_INFO)
            self._writer.add_metadata(CONTROLLER_INFO, controller_info_metadata(values))

    def _count_undecoded(self, reason: str) -> None:
        self._counts.frames_undecoded[reason] = self._counts.frames_undecoded.get(reason, 0) + 1

    # -- typed topics and metadata -----------------------------------------------------------

    def add_topic(self, topic: str, schema_name: str, json_schema: Mapping[str, Any]) -> None:
        """Register a topic for :meth:`write`; ``json_schema`` must pass :func:`check_schema`
        and describe an object. Raises ValueError for a bad, reserved or duplicate topic."""
        if not isinstance(topic, str) or not topic.startswith("/") or len(topic) < 2:
            raise ValueError(f"topic {topic!r} must be a string starting with '/'")
        if topic.startswith(RESERVED_TOPIC_PREFIX):
            raise ValueError(f"topic {topic!r}: {RESERVED_TOPIC_PREFIX}... belongs to the "
                             f"recorder's frame topics")
        if not isinstance(schema_name, str) or not schema_name:
            raise ValueError(f"topic {topic}: schema name {schema_name!r} must be a non-empty "
                             f"string")
        if not isinstance(json_schema, Mapping) or json_schema.get("type") != "object":
            raise ValueError(f"topic {topic}: the schema must describe an object "
                             f"(type 'object'), got {json_schema!r}")
        try:
            check_schema(json_schema)
            encoded = json.dumps(json_schema, allow_nan=False).encode()
        except (ValueError, TypeError) as exc:
            raise ValueError(f"topic {topic}: {exc}") from None
        with self._lock:
            self._require_open()
            if topic in self._topics:
                raise ValueError(f"topic {topic} is already registered")
            self._topics[topic] = _Topic(self._register(topic, schema_name, encoded),
                                         json.loads(encoded))

    def write(self, topic: str, log_time_ns: int, message: Mapping[str, Any]) -> None:
        """Write one message on a topic made with :meth:`add_topic`.

        ``log_time_ns`` is the time the message is about (ns, the same clock as the bus time
        stamps). Raises ValueError naming the topic and field for an unknown topic, a bad time
        or a message that does not match the schema.
        """
        if isinstance(log_time_ns, bool) or not isinstance(log_time_ns, numbers.Integral) \
                or not 0 <= log_time_ns <= MAX_LOG_TIME_NS:
            raise ValueError(f"{topic}: log_time_ns = {log_time_ns!r} must be an integer in "
                             f"[0, 2**64) ns")
        entry = self._topics.get(topic)
        if entry is None or entry.schema is None:
            known = sorted(t for t, e in self._topics.items() if e.schema is not None)
            raise ValueError(f"topic {topic!r} was not added with add_topic (added: {known})")
        try:
            payload = _dumps(conform(entry.schema, message))
        except ValueError as exc:
            raise ValueError(f"{topic} at {int(log_time_ns)} ns: {exc}") from None
        with self._lock:
            self._require_open()
            self._add(entry, int(log_time_ns), payload)
            self._maybe_close_chunk()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write an MCAP metadata record (e.g. ``scenario``, ``parameters``, ``version``).

        Raises ValueError for a non-string key or value, or a name already used.
        """
        if not isinstance(name, str) or not name:
            raise ValueError(f"metadata name {name!r} must be a non-empty string")
        if name in (RECORDER_METADATA, CLOCK_METADATA):
            raise ValueError(f"metadata name {name!r} is the recorder's own")
        if not isinstance(data, Mapping):
            raise ValueError(f"metadata {name}: expected a mapping of strings, got {data!r}")
        for key, value in data.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise ValueError(f"metadata {name}: {key!r} = {value!r}: keys and values must "
                                 f"be strings")
        with self._lock:
            self._require_open()
            if name in self._metadata_names:
                raise ValueError(f"metadata {name!r} was already written")
            self._metadata_names.add(name)
            self._writer.add_metadata(name, dict(data))
            self._stream.flush()

    # -- records outside chunks, chunks, stats, closing ---------------------------------------

    def _register(self, topic: str, schema_name: str, schema: bytes,
                  metadata: Mapping[str, str] | None = None) -> int:
        """Register a JSON topic's schema and channel; returns the channel id.

        The writer holds both in the open chunk until it closes; they are also written here as
        records outside the chunks and handed to the OS at once, so that a file cut at any
        moment has the schema and channel of every message in it, and of every topic made.
        """
        schema_id = self._writer.register_schema(schema_name, SCHEMA_ENCODING, schema)
        channel_id = self._writer.register_channel(topic, MESSAGE_ENCODING, schema_id,
                                                   dict(metadata or {}))
        records = RecordBuilder()
        Schema(id=schema_id, data=schema, encoding=SCHEMA_ENCODING, name=schema_name
               ).write(records)
        Channel(id=channel_id, topic=topic, message_encoding=MESSAGE_ENCODING,
                metadata=dict(metadata or {}), schema_id=schema_id).write(records)
        self._stream.write(records.end())
        self._stream.flush()
        return channel_id

    def _add(self, topic: _Topic, log_ns: int, payload: bytes) -> None:
        log_ns = min(log_ns + self._origin_ns, MAX_LOG_TIME_NS)
        self._writer.add_message(topic.channel_id, log_time=log_ns, data=payload,
                                 publish_time=log_ns,
                                 sequence=topic.count % _SEQUENCE_MODULUS)
        topic.count += 1
        if self._open_chunk_since is None:
            self._open_chunk_since = self._clock()
        self._open_chunk_bytes += len(payload) + _MESSAGE_RECORD_OVERHEAD_BYTES

    def _maybe_close_chunk(self) -> None:
        if self._open_chunk_since is None:
            return
        if (self._open_chunk_bytes >= self._config.chunk_size_bytes
                or self._clock() - self._open_chunk_since >= self._config.flush_interval_s):
            self._close_chunk()

    def _close_chunk(self) -> None:
        if self._open_chunk_since is None:
            return
        self._writer.flush()
        self._counts.chunks_closed += 1
        self._counts.frames_flushed += self._open_chunk_frames
        self._open_chunk_bytes = 0
        self._open_chunk_frames = 0
        self._open_chunk_since = None

    def flush(self) -> None:
        """Close the open chunk now and hand it to the OS (no fsync)."""
        with self._lock:
            self._require_open()
            self._close_chunk()

    @property
    def stats(self) -> RecorderStats:
        with self._lock:
            return self._stats()

    def _stats(self) -> RecorderStats:
        c = self._counts
        return RecorderStats(
            frames_seen=c.frames_seen, frames_recorded=c.frames_recorded,
            frames_decoded=c.frames_decoded, frames_undecoded=dict(c.frames_undecoded),
            frames_bad_timestamp=c.frames_bad_timestamp, frames_lost=c.frames_lost,
            frames_flushed=c.frames_flushed,
            messages_by_topic={t: e.count for t, e in self._topics.items() if e.count},
            chunks_closed=c.chunks_closed)

    @property
    def closed(self) -> bool:
        return self._closed

    def _require_open(self) -> None:
        if self._closed:
            raise RuntimeError("the recorder is closed")

    def close(self) -> None:
        """Write the last chunk, the ``recorder`` metadata and the summary; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._close_chunk()
            stats = self._stats()
            self._writer.add_metadata(RECORDER_METADATA, {
                "frames_seen": str(stats.frames_seen),
                "frames_recorded": str(stats.frames_recorded),
                "frames_decoded": str(stats.frames_decoded),
                "frames_undecoded": json.dumps(dict(stats.frames_undecoded), sort_keys=True),
                "frames_bad_timestamp": str(stats.frames_bad_timestamp),
                "frames_lost": str(stats.frames_lost),
                "chunk_size_bytes": str(self._config.chunk_size_bytes),
                "flush_interval_s": str(self._config.flush_interval_s),
                "compression": self._config.compression,
            })
            self._writer.finish()
            self._stream.flush()
            if self._owns_stream:
                self._stream.close()
            elif self._wrapped_raw:
                self._stream.detach()  # the caller's raw stream stays open, as given
            self._closed = True

    def stop(self) -> None:
        """:class:`can.Listener` API: same as :meth:`close`."""
        self.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _dumps(obj: Mapping[str, Any]) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
