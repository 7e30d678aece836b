"""What identification reads from a recording: the steering frames, the truth, the internals.

Three readers:

* :func:`read_bus`: any log python-can reads (``.mcap`` through the harness's reader plug-in,
  ``.asc``, ``.blf``, ``.log``, ``.csv``, ...), decoded with the DBC. Only bus frames: this is
  what a real car's log holds.
* :func:`read_driving`: the same logs' VehicleDynamics frames beside the steering frames.
* :func:`read_signals`: the same logs' values of any signals, per message.
* :func:`read_mcap`: one pass over a harness recording (``python -m hil run``) with the harness's
  reader (:func:`hil.mcap_reader.read_recording`, imported when called: controller does not
  depend on hil): the bus frames of ``/can/frames`` (decoded here with the DBC, not taken from
  ``/can/decoded``), ``/plant/truth``, ``/controller/internals`` and the metadata records (the
  scenario and the reference path among them). A file cut short (the recorder killed) is read
  up to the cut.

Times are in seconds (the frames' bus time stamps, the topics' log times).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import can
import numpy as np
from mcap.exceptions import McapError

from dbc.codec import Rejected, VehicleDatabase, load_database

if TYPE_CHECKING:
    from hil.mcap_reader import RecordingInfo

FRAMES_TOPIC = "/can/frames"
TRUTH_TOPIC = "/plant/truth"
INTERNALS_TOPIC = "/controller/internals"
COMMAND_MESSAGE = "SteeringCommand"
STATUS_MESSAGE = "SteeringStatus"
DYNAMICS_MESSAGE = "VehicleDynamics"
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


def add_log_arguments(parser: argparse.ArgumentParser, writes: str) -> None:
    """The arguments of a command that reads bus logs: the logs, ``--out`` (what it
    ``writes``) and ``--dbc``."""
    parser.add_argument("recordings", nargs="+", metavar="RECORDING",
                        help="logs python-can reads (.mcap of the harness, .asc, .blf, ...)")
    parser.add_argument("--out", required=True, metavar="FILE.toml",
                        help=f"write {writes} here")
    parser.add_argument("--dbc", metavar="FILE.dbc", default=None,
                        help="the DBC to decode the frames with (default: the project's)")


def check_out(path: str) -> None:
    """ValueError naming ``--out`` unless the file's directory exists (checked before the work,
    not after it)."""
    parent = Path(path).parent
    if not parent.is_dir():
        raise ValueError(f"--out {path}: no directory {parent}")


def write_out(path: str, text: str) -> bool:
    """Write ``text`` to the ``--out`` file; False (and one line on stderr naming it) if the
    system refuses."""
    try:
        Path(path).write_text(text, encoding="utf-8")
    except OSError as exc:
        print(f"error: --out {path}: {exc.strerror or exc}", file=sys.stderr)
        return False
    return True


def last_at_or_before(times_s: np.ndarray, t_s: np.ndarray | float) -> np.ndarray:
    """The index of the last of the sorted ``times_s`` at or before each ``t_s`` (0 for a time
    before the first): the command (or status) in force at ``t_s``."""
    return np.maximum(np.searchsorted(times_s, t_s, side="right") - 1, 0)


@dataclass
class _SteeringBuilder:
    db: VehicleDatabase
    cmd: list[tuple[float, float, bool]] = field(default_factory=list)
    status: list[tuple[float, float, bool]] = field(default_factory=list)

    def add(self, msg: can.Message) -> None:
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return
        spec = self.db.spec_by_id(msg.arbitration_id)
        if spec is None or spec.name not in (COMMAND_MESSAGE, STATUS_MESSAGE):
            return
        decoded = self.db.decode(msg)
        if isinstance(decoded, Rejected):
            return
        _, values, _ = decoded
        t = float(msg.timestamp)
        if spec.name == COMMAND_MESSAGE:
            self.cmd.append((t, values["SteerAngleCmd"], values.get("SteerEnable", 1.0) >= 0.5))
        else:
            state = values.get("ActuatorState", ACTUATOR_ACTIVE)
            self.status.append((t, values["SteerAngleMeas"], round(state) == ACTUATOR_ACTIVE))

    def build(self, source: str, need_commands: bool = True) -> SteeringFrames:
        """The frames; without SteeringStatus frames (or, ``need_commands``, SteeringCommand
        frames) a RecordingError."""
        cmd = sorted(self.cmd)
        status = sorted(self.status)
        if (need_commands and not cmd) or not status:
            raise RecordingError(f"{source}: needs SteeringCommand and SteeringStatus frames, "
                                 f"found {len(cmd)} and {len(status)}" if need_commands else
                                 f"{source}: needs SteeringStatus frames, found none")
        c = np.array(cmd, dtype=float).reshape(-1, 3)
        s = np.array(status, dtype=float)
        return SteeringFrames(source, c[:, 0], c[:, 1], c[:, 2] > 0.5, s[:, 0], s[:, 1],
                              s[:, 2] > 0.5)


def _read_log(path: str | Path, add: Callable[[can.Message], None]) -> None:
    """Every frame of any log python-can reads (the file's suffix picks the reader) to ``add``;
    a harness recording (.mcap) on its run's own clock (:mod:`hil.mcap_format`), as the
    harness's readers read it, rather than python-can's wall-clock times."""
    try:
        if Path(path).suffix.lower() == ".mcap":
            from hil.mcap_io import MCAPReader  # hil depends on controller: import late

            reader = MCAPReader(path, clock="run")
        else:
            reader = can.LogReader(str(path))
    except (ValueError, OSError) as exc:
        raise RecordingError(f"{path}: cannot read: {exc}") from None
    try:
        for msg in reader:
            add(msg)
    except (McapError, ValueError, OSError) as exc:
        raise RecordingError(f"{path}: {exc}") from None
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()


def read_bus(path: str | Path, db: VehicleDatabase | None = None) -> SteeringFrames:
    """The steering frames of any log python-can reads."""
    builder = _SteeringBuilder(db or load_database())
    _read_log(path, builder.add)
    return builder.build(str(path))


@dataclass(frozen=True)
class DrivingFrames:
    """The car's motion as one log's frames give it, in time order.

    dynamics_t_s, speed_mps, yaw_rate_radps, lat_accel_mps2: every VehicleDynamics frame
    (VehicleSpeed, YawRate, LatAccel: the accelerometer's lateral specific force); steering:
    the log's :class:`SteeringFrames` (the measured road-wheel angle among them).
    """

    source: str
    dynamics_t_s: np.ndarray
    speed_mps: np.ndarray
    yaw_rate_radps: np.ndarray
    lat_accel_mps2: np.ndarray
    steering: SteeringFrames


#: the signals :func:`read_driving` reads, by message
DRIVING_SIGNALS = {DYNAMICS_MESSAGE: ("VehicleSpeed", "YawRate", "LatAccel"),
                   STATUS_MESSAGE: ("SteerAngleMeas",)}


def read_driving(path: str | Path, db: VehicleDatabase | None = None) -> DrivingFrames:
    """The VehicleDynamics and steering frames of any log python-can reads (SteeringCommand
    frames too if it has them: a drive steered by hand has none)."""
    db = db or load_database()
    _check_signals(db, DRIVING_SIGNALS)
    steering = _SteeringBuilder(db)
    rows: list[tuple[float, float, float, float]] = []

    def add(msg: can.Message) -> None:
        steering.add(msg)
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return
        spec = db.spec_by_id(msg.arbitration_id)
        if spec is None or spec.name != DYNAMICS_MESSAGE:
            return
        decoded = db.decode(msg)
        if isinstance(decoded, Rejected):
            return
        _, values, _ = decoded
        rows.append((float(msg.timestamp), values["VehicleSpeed"], values["YawRate"],
                     values["LatAccel"]))

    _read_log(path, add)
    if not rows:
        raise RecordingError(f"{path}: needs {DYNAMICS_MESSAGE} frames, found none")
    d = np.array(sorted(rows), dtype=float)
    return DrivingFrames(str(path), d[:, 0], d[:, 1], d[:, 2], d[:, 3],
                         steering.build(str(path), need_commands=False))


def _check_signals(db: VehicleDatabase, signals: Mapping[str, tuple[str, ...]]) -> None:
    """A RecordingError naming a message of ``signals`` the DBC lacks, or its missing signals."""
    for message, names in signals.items():
        try:
            known = {s.name for s in db.cantools.get_message_by_name(message).signals}
        except KeyError:
            known = set()
        missing = [n for n in names if n not in known]
        if missing:
            raise RecordingError(f"the DBC has no {message} with " + ", ".join(missing))


def read_signals(path: str | Path, signals: Mapping[str, tuple[str, ...]],
                 db: VehicleDatabase | None = None) -> dict[str, np.ndarray]:
    """Per message of ``signals`` (message name -> signal names), one row per frame the codec
    accepts, in time order: the time stamp [s], then the signals' values. A RecordingError
    names a message or signal the DBC lacks, or a message the log has no frame of."""
    db = db or load_database()
    _check_signals(db, signals)
    rows: dict[str, list[tuple[float, ...]]] = {message: [] for message in signals}

    def add(msg: can.Message) -> None:
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return
        spec = db.spec_by_id(msg.arbitration_id)
        if spec is None or spec.name not in rows:
            return
        decoded = db.decode(msg)
        if isinstance(decoded, Rejected):
            return
        values = decoded[1]
        rows[spec.name].append((float(msg.timestamp),
                                *(values[n] for n in signals[spec.name])))

    _read_log(path, add)
    out = {}
    for message, names in signals.items():
        if not rows[message]:
            raise RecordingError(f"{path}: needs {message} frames, found none")
        out[message] = np.array(sorted(rows[message]), dtype=float).reshape(-1, 1 + len(names))
    return out


@dataclass(frozen=True)
class HarnessRecording:
    """One harness recording: its steering frames, truth and internals, and what the reader
    found (:class:`hil.mcap_reader.RecordingInfo`: the metadata records among it).

    truth: column name -> array (the fields of ``/plant/truth``, in time order), empty without
    that topic; internals: the ``/controller/internals`` rows (JSON objects), in time order.
    """

    source: str
    steering: SteeringFrames
    truth: dict[str, np.ndarray]
    internals: list[dict]
    internals_t_s: np.ndarray
    info: RecordingInfo

    @property
    def metadata(self) -> Mapping[str, Mapping[str, str]]:
        """The metadata records by name (``scenario`` has ``toml``, ``path`` has ``csv``)."""
        return self.info.metadata


def read_mcap(path: str | Path, db: VehicleDatabase | None = None) -> HarnessRecording:
    """One pass over a harness recording (see the module docstring)."""
    from hil.mcap_format import frame_from_json
    from hil.mcap_reader import read_recording

    builder = _SteeringBuilder(db or load_database())
    truth_rows: list[dict] = []
    internals: list[tuple[int, dict]] = []
    try:
        messages, info = read_recording(path, (FRAMES_TOPIC, TRUTH_TOPIC, INTERNALS_TOPIC))
        for m in messages:
            if m.topic == FRAMES_TOPIC:
                builder.add(frame_from_json(m.data, m.log_time_ns))
            elif m.topic == TRUTH_TOPIC:
                truth_rows.append(m.data)
            else:
                internals.append((m.log_time_ns, m.data))
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc}") from None
    except ValueError as exc:
        raise RecordingError(f"{path}: not a readable harness recording: {exc}") from None
    truth: dict[str, np.ndarray] = {}
    if truth_rows:
        truth_rows.sort(key=lambda r: r["time_s"])
        for name in truth_rows[0]:
            truth[name] = np.array([float(r[name]) for r in truth_rows])
    internals.sort(key=lambda item: item[0])
    return HarnessRecording(str(path), builder.build(str(path)), truth,
                            [row for _, row in internals],
                            np.array([t * 1e-9 for t, _ in internals]), info)
