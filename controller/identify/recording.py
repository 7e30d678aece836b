"""What identification reads from a recording: the steering frames, the truth, the internals.

Two readers:

* :func:`read_bus`: any log python-can reads (``.mcap`` through the harness's reader plug-in,
  ``.asc``, ``.blf``, ``.log``, ``.csv``, ...), decoded with the DBC. Only bus frames: this is
  what a real car's log holds.
* :func:`read_mcap`: one pass over a harness recording (``python -m hil run``): the bus frames of
  ``/can/frames`` (decoded here with the DBC, not taken from ``/can/decoded``), ``/plant/truth``,
  ``/controller/internals`` and the metadata records (the scenario's TOML among them). A file cut
  short (the recorder killed) is read up to the cut.

Times are in seconds (the frames' bus time stamps, the topics' log times).
"""

from __future__ import annotations

import base64
import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata
from mcap.stream_reader import StreamReader

from dbc.codec import Rejected, VehicleDatabase, load_database

FRAMES_TOPIC = "/can/frames"
TRUTH_TOPIC = "/plant/truth"
INTERNALS_TOPIC = "/controller/internals"
COMMAND_MESSAGE = "SteeringCommand"
STATUS_MESSAGE = "SteeringStatus"
#: SteeringStatus.ActuatorState value while the EPS follows the commands
ACTUATOR_ACTIVE = 2


class RecordingError(ValueError):
    """A recording that cannot be used; the message names the file and what is missing."""


@dataclass(frozen=True)
class SteeringFrames:
    """The steering frames of one log, in time order.

    command_t_s, command_rad, command_enabled: every SteeringCommand (SteerAngleCmd, SteerEnable);
    status_t_s, status_rad: every SteeringStatus (SteerAngleMeas); status_active: its
    ActuatorState == Active (all True when the DBC has no ActuatorState).
    """

    source: str
    command_t_s: np.ndarray
    command_rad: np.ndarray
    command_enabled: np.ndarray
    status_t_s: np.ndarray
    status_rad: np.ndarray
    status_active: np.ndarray
    rejected: int = 0


@dataclass
class _SteeringBuilder:
    db: VehicleDatabase
    cmd: list[tuple[float, float, bool]] = field(default_factory=list)
    status: list[tuple[float, float, bool]] = field(default_factory=list)
    rejected: int = 0

    def add(self, msg: can.Message) -> None:
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return
        spec = self.db.spec_by_id(msg.arbitration_id)
        if spec is None or spec.name not in (COMMAND_MESSAGE, STATUS_MESSAGE):
            return
        decoded = self.db.decode(msg)
        if isinstance(decoded, Rejected):
            self.rejected += 1
            return
        _, values, _ = decoded
        t = float(msg.timestamp)
        if spec.name == COMMAND_MESSAGE:
            self.cmd.append((t, values["SteerAngleCmd"], values.get("SteerEnable", 1.0) >= 0.5))
        else:
            state = values.get("ActuatorState", ACTUATOR_ACTIVE)
            self.status.append((t, values["SteerAngleMeas"], round(state) == ACTUATOR_ACTIVE))

    def build(self, source: str) -> SteeringFrames:
        cmd = sorted(self.cmd)
        status = sorted(self.status)
        if not cmd or not status:
            raise RecordingError(f"{source}: needs SteeringCommand and SteeringStatus frames, "
                                 f"found {len(cmd)} and {len(status)}")
        c = np.array(cmd, dtype=float)
        s = np.array(status, dtype=float)
        return SteeringFrames(source, c[:, 0], c[:, 1], c[:, 2] > 0.5, s[:, 0], s[:, 1],
                              s[:, 2] > 0.5, self.rejected)


def read_bus(path: str | Path, db: VehicleDatabase | None = None) -> SteeringFrames:
    """The steering frames of any log python-can reads (the file's suffix picks the reader)."""
    builder = _SteeringBuilder(db or load_database())
    try:
        reader = can.LogReader(str(path))
    except (ValueError, OSError) as exc:
        raise RecordingError(f"{path}: cannot read: {exc}") from None
    try:
        for msg in reader:
            builder.add(msg)
    except (McapError, ValueError, OSError) as exc:
        raise RecordingError(f"{path}: {exc}") from None
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()
    return builder.build(str(path))


@dataclass(frozen=True)
class HarnessRecording:
    """One harness recording: its steering frames, truth and internals, and its metadata.

    truth: column name -> array (the fields of ``/plant/truth``), empty without that topic;
    internals: the ``/controller/internals`` rows (JSON objects), in time order;
    metadata: the metadata records by name (``scenario`` has ``toml``).
    """

    source: str
    steering: SteeringFrames
    truth: dict[str, np.ndarray]
    internals: list[dict]
    internals_t_s: np.ndarray
    metadata: dict[str, dict[str, str]]
    complete: bool


def _frame(data: dict, log_time_ns: int) -> can.Message:
    return can.Message(timestamp=log_time_ns * 1e-9, arbitration_id=int(data["arbitration_id"]),
                       is_extended_id=bool(data.get("is_extended_id", False)),
                       is_remote_frame=bool(data.get("is_remote_frame", False)),
                       is_error_frame=bool(data.get("is_error_frame", False)),
                       dlc=int(data["dlc"]), data=base64.b64decode(data["data"]),
                       is_fd=bool(data.get("is_fd", False)))


def read_mcap(path: str | Path, db: VehicleDatabase | None = None,
              topics: Iterable[str] = (FRAMES_TOPIC, TRUTH_TOPIC, INTERNALS_TOPIC)
              ) -> HarnessRecording:
    """One pass over a harness recording (see the module docstring)."""
    wanted = set(topics)
    builder = _SteeringBuilder(db or load_database())
    channels: dict[int, str] = {}
    truth_rows: list[dict] = []
    internals: list[tuple[int, dict]] = []
    metadata: dict[str, dict[str, str]] = {}
    complete = False
    try:
        with Path(path).open("rb") as stream:
            try:
                for record in StreamReader(stream, validate_crcs=True).records:
                    if isinstance(record, Channel):
                        channels[record.id] = record.topic
                    elif isinstance(record, Metadata):
                        metadata[record.name] = dict(record.metadata)
                    elif isinstance(record, Message):
                        topic = channels.get(record.channel_id)
                        if topic not in wanted:
                            continue
                        data = json.loads(record.data)
                        if topic == FRAMES_TOPIC:
                            builder.add(_frame(data, record.log_time))
                        elif topic == TRUTH_TOPIC:
                            truth_rows.append(data)
                        else:
                            internals.append((record.log_time, data))
                    elif isinstance(record, Footer):
                        complete = True
            except (McapError, EOFError, ValueError) as exc:
                if not channels:
                    raise RecordingError(f"{path}: not a readable MCAP file: {exc}") from None
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc}") from None
    truth: dict[str, np.ndarray] = {}
    if truth_rows:
        truth_rows.sort(key=lambda r: r["time_s"])
        for name in truth_rows[0]:
            truth[name] = np.array([float(r[name]) for r in truth_rows])
    internals.sort(key=lambda item: item[0])
    return HarnessRecording(str(path), builder.build(str(path)), truth,
                            [row for _, row in internals],
                            np.array([t * 1e-9 for t, _ in internals]), metadata, complete)
