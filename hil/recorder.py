"""The MCAP recording of a HIL run: every CAN frame, its decoded signals, the harness's own topics.

Every channel is JSON-encoded (message encoding ``json``) with a ``jsonschema`` schema, so Foxglove
lists, shows and plots a recording as it is:

``/can/frames``
    every frame seen, whatever its id, length or kind (error and remote frames too): fields
    ``arbitration_id``, ``is_extended_id``, ``is_remote_frame``, ``is_error_frame``, ``dlc``,
    ``data`` (base64, the way Foxglove expects bytes in JSON), ``channel`` (a string, ``""``
    when the bus gave none), and ``is_fd``, ``bitrate_switch``, ``error_state_indicator``,
    ``is_rx`` so that a frame reads back exactly. Log time and publish time are the frame's bus
    time stamp in integer nanoseconds.
``/can/decoded/<MessageName>``
    for each frame that passes the DBC's stateless checks (:meth:`dbc.codec.VehicleDatabase
    .decode`: id, frame type, length, E2E CRC, signal ranges) its physical signal values as
    numbers and its ``E2E_Counter``, at the frame's log time. The schema's ``title`` and
    ``description`` of each signal carry the unit and the DBC comment. A frame that does not
    decode is only on ``/can/frames`` and is counted by reason in :class:`RecorderStats`.
    Alive-counter sequencing is a receiver's business, not the recorder's: a repeated counter
    still decodes.
any topic made with :meth:`Recorder.add_topic`
    e.g. ``/plant/truth`` and ``/controller/internals``; each message is checked against the
    topic's schema before it is written.

Metadata records (:meth:`Recorder.add_metadata`) carry the scenario, the parameters and the
project version; on close the recorder adds one named ``recorder`` with its own counts.

Durability. Messages are grouped in chunks (zstd-compressed when ``zstandard`` is installed,
else lz4, else none). The recorder closes the open chunk once it holds ``chunk_size_bytes`` of
uncompressed message records (default 128 KiB) or once its first message is ``flush_interval_s``
old (default 1 s, checked at each write), and hands a closed chunk to the operating system at
once (:meth:`mcap.writer.Writer.flush`). A process killed with SIGKILL therefore loses at most the
open chunk: the HIL's bus traffic (420 frames/s, about 160 kB/s of records uncompressed, 26 kB/s
of file with zstd) fills a chunk in about 0.8 s of bus time. The summary (statistics, chunk and
message indexes) is written on close. The reader (:func:`iter_messages`, :func:`iter_frames`,
:func:`inspect_recording`) reads the file front to back and stops quietly where a killed
recorder cut it, returning every complete chunk.
"""

from __future__ import annotations

import base64
import binascii
import importlib.util
import json
import logging
import math
import numbers
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import IO, Any

import can
import numpy as np
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from dbc.codec import COUNTER_SIGNAL, MessageSpec, Rejected, VehicleDatabase

_log = logging.getLogger(__name__)

FRAMES_TOPIC = "/can/frames"
DECODED_TOPIC_PREFIX = "/can/decoded/"
RESERVED_TOPIC_PREFIX = "/can/"
RECORDER_METADATA = "recorder"
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
FRAME_SCHEMA_NAME = "tubesteer.CanFrame"

_NS_PER_S = 1_000_000_000
_MAX_LOG_TIME_NS = 2**64 - 1
# Opcode, record length, channel id, sequence, log time, publish time: what an MCAP message
# record adds to its payload, so that chunk_size_bytes counts what the chunk really holds.
_MESSAGE_RECORD_OVERHEAD_BYTES = 1 + 8 + 2 + 4 + 8 + 8
_SEQUENCE_MODULUS = 2**32
_LEAF_TYPES = ("number", "integer", "string", "boolean")
_COMPRESSIONS = ("auto", "zstd", "lz4", "none")


def decoded_topic(message_name: str) -> str:
    """The topic of a DBC message's decoded signals."""
    return DECODED_TOPIC_PREFIX + message_name


# --------------------------------------------------------------------------------------------
# Time stamps


def seconds_to_ns(timestamp_s: float) -> int:
    """A bus time stamp in seconds as integer nanoseconds, exactly rounded.

    Splitting off the whole seconds first keeps the rounding exact: ``t * 1e9`` on a Unix time
    stamp (about 1.7e18 ns) has a float spacing of 256 ns. Raises ValueError for a time MCAP
    cannot hold (negative, not finite, beyond 2**64 ns).
    """
    t = float(timestamp_s)
    if not math.isfinite(t) or t < 0.0:
        raise ValueError(f"time stamp {timestamp_s!r} s is not a finite time >= 0")
    whole = math.floor(t)
    ns = whole * _NS_PER_S + round((t - whole) * _NS_PER_S)
    if ns > _MAX_LOG_TIME_NS:
        raise ValueError(f"time stamp {timestamp_s!r} s is beyond 2**64 ns")
    return ns


def ns_to_seconds(log_time_ns: int) -> float:
    """Integer nanoseconds as float seconds, correctly rounded (int / int division)."""
    return log_time_ns / _NS_PER_S


# --------------------------------------------------------------------------------------------
# The frame record


FRAME_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "CAN frame",
    "description": "One frame as seen on the bus; log time is its bus time stamp in ns.",
    "properties": {
        "arbitration_id": {"type": "integer", "title": "arbitration id",
                           "description": "11-bit or 29-bit identifier"},
        "is_extended_id": {"type": "boolean", "description": "29-bit identifier"},
        "is_remote_frame": {"type": "boolean", "description": "remote transmission request"},
        "is_error_frame": {"type": "boolean", "description": "error frame"},
        "dlc": {"type": "integer", "title": "dlc [bytes]",
                "description": "data length as python-can reports it, in bytes"},
        "data": {"type": "string", "contentEncoding": "base64",
                 "description": "payload bytes, base64"},
        "channel": {"type": "string",
                    "description": "bus channel the frame was seen on; empty when unknown"},
        "is_fd": {"type": "boolean", "description": "CAN FD frame"},
        "bitrate_switch": {"type": "boolean", "description": "CAN FD bit rate switch"},
        "error_state_indicator": {"type": "boolean", "description": "CAN FD ESI"},
        "is_rx": {"type": "boolean", "description": "received (true) or sent by this node"},
    },
    "required": ["arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
                 "dlc", "data", "channel"],
}


def frame_to_json(msg: can.Message) -> dict[str, Any]:
    """The ``/can/frames`` record of a frame (its time stamp goes in the MCAP log time)."""
    return {
        "arbitration_id": int(msg.arbitration_id),
        "is_extended_id": bool(msg.is_extended_id),
        "is_remote_frame": bool(msg.is_remote_frame),
        "is_error_frame": bool(msg.is_error_frame),
        "dlc": int(msg.dlc),
        "data": base64.b64encode(bytes(msg.data)).decode("ascii"),
        "channel": "" if msg.channel is None else str(msg.channel),
        "is_fd": bool(msg.is_fd),
        "bitrate_switch": bool(msg.bitrate_switch),
        "error_state_indicator": bool(msg.error_state_indicator),
        "is_rx": bool(msg.is_rx),
    }


def frame_from_json(record: Mapping[str, Any], log_time_ns: int) -> can.Message:
    """A ``/can/frames`` record back as a :class:`can.Message` (time stamp in s).

    The channel comes back as the string recorded, ``None`` when it was empty. The frame is
    rebuilt unchecked, so a malformed frame reads back as malformed as it was recorded. Raises
    ValueError naming the field for a record that is not a frame record.
    """
    where = f"{FRAMES_TOPIC} at {log_time_ns} ns"

    def get(name: str, kind: type, default: Any = None) -> Any:
        if name not in record:
            if default is None:
                raise ValueError(f"{where}: field {name!r} is missing")
            return default
        value = record[name]
        if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
            raise ValueError(f"{where}: field {name!r} = {value!r} is not an integer")
        if not isinstance(value, kind):
            raise ValueError(f"{where}: field {name!r} = {value!r} is not a {kind.__name__}")
        return value

    try:
        data = base64.b64decode(get("data", str), validate=True)
    except binascii.Error as exc:
        raise ValueError(f"{where}: field 'data' is not base64: {exc}") from None
    channel = get("channel", str)
    return can.Message(
        timestamp=ns_to_seconds(log_time_ns),
        arbitration_id=get("arbitration_id", int),
        is_extended_id=get("is_extended_id", bool),
        is_remote_frame=get("is_remote_frame", bool),
        is_error_frame=get("is_error_frame", bool),
        dlc=get("dlc", int),
        data=data,
        channel=channel or None,
        is_fd=get("is_fd", bool, False),
        bitrate_switch=get("bitrate_switch", bool, False),
        error_state_indicator=get("error_state_indicator", bool, False),
        is_rx=get("is_rx", bool, True),
        check=False,
    )


def decoded_schema(spec: MessageSpec) -> dict[str, Any]:
    """The JSON schema of ``/can/decoded/<spec.name>``: one number per payload signal."""
    properties: dict[str, Any] = {}
    for s in spec.payload_signals:
        unit = s.unit or "no unit"
        properties[s.name] = {
            "type": "number",
            "title": f"{s.name} [{s.unit}]" if s.unit else s.name,
            "description": f"{s.comment} Unit: {unit}; DBC range [{s.minimum:g}, "
                           f"{s.maximum:g}], resolution {s.scale:g}.".strip(),
        }
    counter = next(s for s in spec.signals if s.name == COUNTER_SIGNAL)
    properties[COUNTER_SIGNAL] = {"type": "integer", "title": COUNTER_SIGNAL,
                                  "description": counter.comment}
    return {
        "type": "object",
        "title": spec.name,
        "description": f"{spec.comment} CAN id 0x{spec.frame_id:03X}; physical values of "
                       f"the frames that passed the DBC checks.".strip(),
        "properties": properties,
        "required": list(properties),
    }


# --------------------------------------------------------------------------------------------
# Typed topics: JSON schemas Foxglove can plot, and messages checked against them


def number_field(description: str, unit: str = "") -> dict[str, Any]:
    """A number property; ``unit`` goes in the title Foxglove shows."""
    return {"type": "number", "description": description, **({"title": unit} if unit else {})}


def number_array_field(description: str, unit: str = "") -> dict[str, Any]:
    """An array-of-numbers property (a state vector, a plan)."""
    return {"type": "array", "items": {"type": "number"}, "description": description,
            **({"title": unit} if unit else {})}


def nullable(field: Mapping[str, Any]) -> dict[str, Any]:
    """``field`` (a number property or an array of numbers) that also takes null where the
    producer has no finite value (JSON has no NaN): ``"type": ["number", "null"]``."""
    out = dict(field)
    if out["type"] == "array":
        out["items"] = {**out["items"], "type": [out["items"]["type"], "null"]}
    else:
        out["type"] = [out["type"], "null"]
    return out


def string_field(description: str) -> dict[str, Any]:
    """A string property."""
    return {"type": "string", "description": description}


def object_schema(title: str, description: str, properties: Mapping[str, Mapping[str, Any]],
                  required: Iterable[str] | None = None) -> dict[str, Any]:
    """A top-level topic schema; every property required unless ``required`` says otherwise."""
    props = {k: dict(v) for k, v in properties.items()}
    return {"type": "object", "title": title, "description": description, "properties": props,
            "required": list(props) if required is None else list(required)}


def check_schema(schema: Mapping[str, Any], path: str = "") -> None:
    """Raise ValueError naming the property if ``schema`` is not one Foxglove can show.

    Accepted: objects with ``properties`` (and optional ``required``), arrays with ``items``,
    and the leaf types number, integer, string, boolean, each with one ``type``; the only union
    is a leaf type or null (``["number", "null"]``). Annotations (title, description,
    contentEncoding, ...) are free.
    """
    where = path or "the schema"
    if not isinstance(schema, Mapping):
        raise ValueError(f"{where}: a schema node must be an object, got {schema!r}")
    kind = schema.get("type")
    if isinstance(kind, list):
        if len(kind) != 2 or kind[1] != "null" or kind[0] not in _LEAF_TYPES:
            raise ValueError(f"{where}: type {kind!r}: the only union is [leaf type, 'null']")
        return
    if kind == "object":
        props = schema.get("properties")
        if not isinstance(props, Mapping):
            raise ValueError(f"{where}: an object needs a 'properties' object")
        for name, sub in props.items():
            if not isinstance(name, str) or not name:
                raise ValueError(f"{where}: property name {name!r} is not a non-empty string")
            check_schema(sub, f"{path}.{name}" if path else name)
        required = schema.get("required", [])
        if not isinstance(required, list) or not all(isinstance(r, str) for r in required):
            raise ValueError(f"{where}: 'required' must be a list of property names")
        unknown = sorted(set(required) - set(props))
        if unknown:
            raise ValueError(f"{where}: 'required' names unknown properties {unknown}")
    elif kind == "array":
        check_schema(schema.get("items"), f"{path}[]")
    elif kind not in _LEAF_TYPES:
        raise ValueError(f"{where}: type {kind!r} is not one of object, array, "
                         f"{', '.join(_LEAF_TYPES)}")


def conform(schema: Mapping[str, Any], value: Any, path: str = "") -> Any:
    """``value`` as plain JSON data checked against a schema that passed :func:`check_schema`.

    numpy scalars and arrays are accepted and converted. Raises ValueError naming the field for
    a wrong type, a missing required or an unknown property, and for NaN or infinity (JSON has
    neither; a field typed ``[leaf, "null"]`` takes None for them).
    """
    kind = schema["type"]
    where = path or "the message"
    if isinstance(kind, list):
        if value is None:
            return None
        kind = kind[0]
    if kind == "number":
        if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
            raise ValueError(f"{where} = {value!r} is not a number")
        number = float(value)
        if not math.isfinite(number):
            raise ValueError(f"{where} is {number!r}: JSON has no NaN or infinity")
        return number
    if kind == "integer":
        if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Integral):
            raise ValueError(f"{where} = {value!r} is not an integer")
        return int(value)
    if kind == "string":
        if not isinstance(value, str):
            raise ValueError(f"{where} = {value!r} is not a string")
        return value
    if kind == "boolean":
        if not isinstance(value, bool | np.bool_):
            raise ValueError(f"{where} = {value!r} is not a boolean")
        return bool(value)
    if kind == "array":
        if isinstance(value, np.ndarray):
            if value.ndim == 0:
                raise ValueError(f"{where} is a 0-d array, not an array")
            value = list(value)
        if not isinstance(value, list | tuple):
            raise ValueError(f"{where} = {value!r} is not an array")
        items = schema["items"]
        return [conform(items, v, f"{path}[{i}]") for i, v in enumerate(value)]
    if not isinstance(value, Mapping):
        raise ValueError(f"{where} = {value!r} is not an object")
    props = schema["properties"]
    unknown = sorted(set(value) - set(props))
    if unknown:
        raise ValueError(f"{where}: unknown fields {unknown} (the schema has {sorted(props)})")
    missing = [r for r in schema.get("required", []) if r not in value]
    if missing:
        raise ValueError(f"{where}: missing required fields {missing}")
    return {k: conform(props[k], v, f"{path}.{k}" if path else k) for k, v in value.items()}


# --------------------------------------------------------------------------------------------
# Writing


def _available_compression(name: str) -> CompressionType:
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
        _available_compression(self.compression)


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
    ``flush_interval_s``.
    """

    def __init__(self, output: str | Path | IO[bytes], db: VehicleDatabase | None = None, *,
                 config: RecorderConfig | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._config = config or RecorderConfig()
        self._db = db
        self._clock = clock
        self._lock = threading.Lock()
        if isinstance(output, str | Path):
            self._stream: IO[bytes] = Path(output).open("wb")  # noqa: SIM115 (closed in close)
            self._owns_stream = True
        else:
            self._stream = output
            self._owns_stream = False
        # The recorder closes chunks itself (below); the writer's own size trigger is a backstop
        # set beyond it so that every chunk is closed through flush() and reaches the OS at once.
        self._writer = Writer(self._stream, chunk_size=2 * self._config.chunk_size_bytes,
                              compression=_available_compression(self._config.compression))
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
        frame_schema = self._writer.register_schema(
            FRAME_SCHEMA_NAME, SCHEMA_ENCODING, json.dumps(FRAME_SCHEMA).encode())
        self._topics[FRAMES_TOPIC] = _Topic(
            self._writer.register_channel(FRAMES_TOPIC, MESSAGE_ENCODING, frame_schema), None)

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
            schema_id = self._writer.register_schema(
                f"tubesteer.decoded.{spec.name}", SCHEMA_ENCODING,
                json.dumps(decoded_schema(spec)).encode())
            topic = _Topic(self._writer.register_channel(
                decoded_topic(spec.name), MESSAGE_ENCODING, schema_id,
                {"frame_id": f"0x{spec.frame_id:03X}"}), None)
            self._topics[decoded_topic(spec.name)] = topic
        self._add(topic, log_ns, _dumps({**values, COUNTER_SIGNAL: counter}))
        self._counts.frames_decoded += 1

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
            schema_id = self._writer.register_schema(schema_name, SCHEMA_ENCODING, encoded)
            self._topics[topic] = _Topic(
                self._writer.register_channel(topic, MESSAGE_ENCODING, schema_id),
                json.loads(encoded))

    def write(self, topic: str, log_time_ns: int, message: Mapping[str, Any]) -> None:
        """Write one message on a topic made with :meth:`add_topic`.

        ``log_time_ns`` is the time the message is about (ns, the same clock as the bus time
        stamps). Raises ValueError naming the topic and field for an unknown topic, a bad time
        or a message that does not match the schema.
        """
        if isinstance(log_time_ns, bool) or not isinstance(log_time_ns, numbers.Integral) \
                or not 0 <= log_time_ns <= _MAX_LOG_TIME_NS:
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
        if name == RECORDER_METADATA:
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

    # -- chunks, stats, closing ---------------------------------------------------------------

    def _add(self, topic: _Topic, log_ns: int, payload: bytes) -> None:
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


# --------------------------------------------------------------------------------------------
# Reading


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
    info: dict[str, Any] = {"metadata": {}, "schemas": {}}
    counts: dict[str, int] = {}
    start: int | None = None
    end: int | None = None
    for m in _iter_json(source, None, False, info):
        counts[m.topic] = counts.get(m.topic, 0) + 1
        start = m.log_time_ns if start is None else min(start, m.log_time_ns)
        end = m.log_time_ns if end is None else max(end, m.log_time_ns)
    return RecordingInfo(complete=info["complete"], problem=info["problem"],
                         message_counts=counts, metadata=info["metadata"],
                         schemas=info["schemas"], start_ns=start, end_ns=end)
