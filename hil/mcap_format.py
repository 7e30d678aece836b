"""What a HIL run's MCAP recording holds: its topics, encodings and time stamps, the frame record.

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
    decode is only on ``/can/frames`` and is counted by reason in
    :class:`hil.recorder.RecorderStats`. Alive-counter sequencing is a receiver's business, not
    the recorder's: a repeated counter still decodes.
any topic made with :meth:`hil.recorder.Recorder.add_topic`
    e.g. ``/plant/truth`` and ``/controller/internals``; each message is checked against the
    topic's schema (:mod:`hil.json_schema`) before it is written.

Metadata records (:meth:`hil.recorder.Recorder.add_metadata`) carry the scenario, the parameters
and the project version; on close the recorder adds one named ``recorder`` with its own counts.

Time stamps. A real-time run records the bus's own time stamps (the wall clock). A lockstep run
runs on a clock of its own that starts at 0 s; its recorder writes every log time as that
clock's time plus the wall-clock moment the run started, and says so in a metadata record named
``clock`` (``origin_ns``, written before any message), so that the recording, and an ASC or BLF
file converted from it, carry the day it was made. :mod:`hil.mcap_reader` reads the run's own
clock back by default (log time less the origin) and the log times as written with
``clock="recorded"`` (the python-can reader, :mod:`hil.mcap_io`, does).
The writer is :mod:`hil.recorder`, the reader :mod:`hil.mcap_reader`; :mod:`hil.mcap_recover`
makes a recording cut short (the recorder killed) a complete file again.
"""

from __future__ import annotations

import base64
import binascii
import math
from collections.abc import Mapping
from typing import Any

import can

from dbc.codec import COUNTER_SIGNAL, MessageSpec

FRAMES_TOPIC = "/can/frames"
DECODED_TOPIC_PREFIX = "/can/decoded/"
RESERVED_TOPIC_PREFIX = "/can/"
RECORDER_METADATA = "recorder"
#: the metadata record of a recording whose log times are a run clock's plus ``origin_ns``
CLOCK_METADATA = "clock"
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
FRAME_SCHEMA_NAME = "tubesteer.CanFrame"

_NS_PER_S = 1_000_000_000
MAX_LOG_TIME_NS = 2**64 - 1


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
    if ns > MAX_LOG_TIME_NS:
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
