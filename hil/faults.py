"""Faults injected on the bus of a lockstep run, from the ``[[faults]]`` tables of a scenario.

The injector sits between each node and the bus: what a node sends passes
:meth:`FaultInjector.plant_frames` or :meth:`FaultInjector.controller_frames` before it goes on
the bus, and :meth:`FaultInjector.intruder_frames` adds a third sender's frames. Every frame on
the bus is then received by both nodes and the recorder as usual, so the recording holds the
traffic as the fault made it. A fault acts on the frames stamped within ``[at_s, at_s +
duration_s)`` (lockstep time, seconds from the start of the run); ``count`` (where given) caps
how many frames it touches.

Kinds (``messages`` names DBC messages; ``signal`` one of their signals):

    drop        the frames are lost
    delay       the frames arrive ``value`` seconds late (stamped when they arrive)
    duplicate   each frame arrives twice
    reorder     the step's frames of ``messages`` arrive in reverse order: frames stamped alike
                (a pose's two halves) swap places, and the frames of one message swap
                their contents, each arrival keeping its time (later data first)
    corrupt     byte ``byte`` of each frame is inverted (the CRC no longer matches)
    freeze      the frame sent just before the fault is sent again instead, bytes and alive
                counter unchanged (a sender whose counter stopped)
    replay      the frame of the same message ``value`` seconds older is sent instead
    stuck       ``signal`` keeps its value of the fault's first frame; CRC and counter valid
    bias        ``value`` is added to ``signal`` (within its DBC range); CRC and counter valid
    silence     nothing from ``sender`` ("Plant" or "Controller")
    babble      a third sender floods identifier ``frame_id`` at ``value`` frames per second
    forge       a third sender sends its own SteeringCommand every 20 ms, enabled, stepping
                towards ``value`` degrees at the rate limit, with a valid CRC and its own
                alive counter (what E2E alone cannot tell from the controller's), but without
                the run's key: its MAC is zero; with ``messages = ["DriverRequest"]`` it sends
                the driver's request every 50 ms instead, the engage request released and
                ``value`` N m of hand torque (a forged takeover)
    forge_with_key  the same sender holding the run's key (a key that leaked): it
                authenticates its frames, with a freshness far ahead of the sender's it
                imitates and its own syncs

and, inside the controller rather than on the bus (:mod:`hil.controller_faults`): ``solver``
(every QP solve fails) and ``non_finite`` (the filter's estimate turns NaN); and of a real-time
run only (:mod:`hil.realtime`): ``restart``, the controller process killed (SIGKILL, as a
crash) ``at_s`` after the plant's first frame on the bus and started again ``duration_s``
later (the fault must end before the run does).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from dbc.codec import Rejected, Sender, VehicleDatabase
from dbc.secoc import SecOcSender

MESSAGE_KINDS = ("drop", "delay", "duplicate", "reorder", "corrupt", "freeze", "replay",
                 "stuck", "bias")
#: the kinds that act inside the controller (hil.controller_faults), not on its frames
CONTROLLER_KINDS = ("solver", "non_finite")
FORGE_KINDS = ("forge", "forge_with_key")
#: the kinds of a real-time run alone (hil.realtime): the controller is a process there
REALTIME_KINDS = ("restart",)
KINDS = (*MESSAGE_KINDS, "silence", "babble", *FORGE_KINDS, *CONTROLLER_KINDS, *REALTIME_KINDS)
#: where a forger with the key starts its freshness: far ahead of any controller's
FORGED_FRESHNESS = 1 << 24
#: the messages a forger sends (the first without ``messages``)
FORGED = ("SteeringCommand", "DriverRequest")
SENDERS = ("Plant", "Controller")
#: the rate limit a forging sender keeps to, so that the EPS's own check alone cannot stop it
FORGE_RATE_RADPS = math.radians(15.0)
FORGE_PERIOD_S = 0.02
#: the most frames a babbling sender puts on the bus per second (about a 500 kbit/s bus full)
MAX_BABBLE_HZ = 4000.0
#: the oldest frame a replay can send [s] (the history kept: 3000 frames of a 10 ms message)
REPLAY_MAX_S = 25.0


class FaultError(ValueError):
    """A ``[[faults]]`` table that cannot be used; the message names the fault and the key."""


@dataclass(frozen=True)
class Fault:
    """One fault: its ``kind`` (module docstring), when [s], and what it acts on."""

    kind: str
    at_s: float
    duration_s: float
    messages: tuple[str, ...] = ()
    signal: str = ""
    sender: str = ""
    value: float = 0.0
    byte: int = 2
    frame_id: int = 0x7FF
    count: int | None = None

    def active(self, t_s: float) -> bool:
        return self.at_s <= t_s < self.at_s + self.duration_s

    @property
    def end_s(self) -> float:
        return self.at_s + self.duration_s


_KEYS = {"kind", "at_s", "duration_s", "messages", "signal", "sender", "value", "byte",
         "frame_id", "count"}


def parse_faults(raw: Any, db: VehicleDatabase, source: str = "scenario") -> tuple[Fault, ...]:
    """The ``[[faults]]`` array of a scenario as Faults; a FaultError names the bad key."""
    if not isinstance(raw, list) or not all(isinstance(t, Mapping) for t in raw):
        raise FaultError(f"{source}: faults must be an array of tables ([[faults]])")
    if len(raw) > 50:
        raise FaultError(f"{source}: {len(raw)} faults, at most 50")
    return tuple(_parse_one(table, db, f"{source}: faults[{i}]") for i, table in enumerate(raw))


def _parse_one(table: Mapping[str, Any], db: VehicleDatabase, where: str) -> Fault:
    unknown = set(table) - _KEYS
    if unknown:
        raise FaultError(f"{where}: unknown keys {sorted(unknown)} (allowed: {sorted(_KEYS)})")
    kind = table.get("kind")
    if kind not in KINDS:
        raise FaultError(f"{where}.kind = {kind!r}: must be one of {', '.join(KINDS)}")

    def number(key: str, default: float | None, lo: float, hi: float) -> float:
        v = table.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float) or not lo <= v <= hi:
            raise FaultError(f"{where}.{key} = {v!r}: must be a number in [{lo:g}, {hi:g}]")
        return float(v)

    at = number("at_s", None, 0.0, 1e6)
    duration = number("duration_s", None, 1e-6, 1e6)
    messages = table.get("messages", [])
    if not isinstance(messages, list) or not all(isinstance(m, str) for m in messages):
        raise FaultError(f"{where}.messages must be an array of message names")
    known = {m.name for m in db.messages}
    for m in messages:
        if m not in known:
            raise FaultError(f"{where}.messages: {m!r} is not a DBC message "
                             f"({', '.join(sorted(known))})")
    if kind in MESSAGE_KINDS and not messages:
        raise FaultError(f"{where}: kind {kind!r} needs messages = [...]")
    if kind in FORGE_KINDS and messages not in ([], *([m] for m in FORGED)):
        raise FaultError(f"{where}.messages: kind {kind!r} forges one of {', '.join(FORGED)}")
    signal = table.get("signal", "")
    if kind in ("stuck", "bias"):
        if len(messages) != 1:
            raise FaultError(f"{where}: kind {kind!r} takes one message")
        names = {s.name for s in db.spec(messages[0]).payload_signals}
        if signal not in names:
            raise FaultError(f"{where}.signal = {signal!r}: not a signal of {messages[0]} "
                             f"({', '.join(sorted(names))})")
    sender = table.get("sender", "")
    if kind == "silence" and sender not in SENDERS:
        raise FaultError(f"{where}.sender = {sender!r}: must be one of {', '.join(SENDERS)}")
    limits = {"delay": (0.0, 1.0), "replay": (0.01, REPLAY_MAX_S), "bias": (-1e3, 1e3),
              "babble": (1.0, MAX_BABBLE_HZ), "forge": (-25.0, 25.0),
              "forge_with_key": (-25.0, 25.0)}
    value = number("value", None, *limits[kind]) if kind in limits else 0.0
    byte = int(number("byte", 2, 0, 7))
    frame_id = int(number("frame_id", 0x7FF, 0, 0x7FF))
    count = table.get("count")
    if count is not None and (isinstance(count, bool) or not isinstance(count, int)
                              or count < 1):
        raise FaultError(f"{where}.count = {count!r}: must be an integer >= 1")
    return Fault(kind, at, duration, tuple(messages), signal, sender, value, byte, frame_id,
                 count)


class FaultInjector:
    """Applies a scenario's faults to the frames of a lockstep run (module docstring).

    ``touched`` counts the frames each fault acted on, ``dropped`` the frames the faults took
    off the bus (so that a recorder's losses can be told from the faults').
    """

    def __init__(self, faults: tuple[Fault, ...], db: VehicleDatabase, seed: int = 0,
                 key: bytes | None = None) -> None:
        self.faults = faults
        self._db = db
        self._names = {m.frame_id: m.name for m in db.messages}
        self._senders = {m.name: m.senders[0] if m.senders else "" for m in db.messages}
        self.touched = [0] * len(faults)
        self.dropped = 0
        self._history: dict[str, deque[can.Message]] = {}
        self._frozen: dict[tuple[int, str], can.Message] = {}
        self._stuck: dict[int, float] = {}
        self._held: list[can.Message] = []
        self._intruder = Sender(db, channel="intruder")
        # the same third sender with the run's key (``key``: the one the EPS checks)
        self._keyed_intruder = Sender(db, channel="intruder", authentication=None if key is None
                                      else SecOcSender(key, first_freshness=FORGED_FRESHNESS))
        self._forge_angle = 0.0
        self._next_tick: dict[int, int] = {}
        self._rng = np.random.default_rng(seed)

    # ---- the nodes' frames
    def plant_frames(self, frames: list[can.Message], step_s: float) -> list[can.Message]:
        """The plant's frames of the step that ends at ``step_s`` [s] as the bus gets them."""
        return self._apply(frames, step_s, "Plant")

    def controller_frames(self, frames: list[can.Message], step_s: float) -> list[can.Message]:
        return self._apply(frames, step_s, "Controller")

    def _apply(self, frames: list[can.Message], step_s: float, sender: str) -> list[can.Message]:
        out: list[can.Message] = []
        for frame in frames:
            out.extend(self._one(frame, sender))
        for i, fault in enumerate(self.faults):
            if fault.kind == "reorder":
                out = self._reorder(i, fault, out)
        # frames held back by a delay, due by the end of this step
        due = [f for f in self._held if f.timestamp <= step_s + 1e-9
               and self._senders.get(self._name(f)) == sender]
        if due:
            self._held = [f for f in self._held if f not in due]
            out = sorted(out + due, key=lambda f: f.timestamp)
        return out

    def _reorder(self, i: int, fault: Fault, frames: list[can.Message]) -> list[can.Message]:
        """The reorder fault on one step's frames (module docstring), within its count."""
        picked = [k for k, f in enumerate(frames) if self._name(f) in fault.messages
                  and fault.active(f.timestamp)]
        if fault.count is not None:
            picked = picked[:max(0, fault.count - self.touched[i])]
        if len(picked) < 2:
            return frames
        self.touched[i] += len(picked)
        out = list(frames)
        # the arrival order reversed: later frames take the earlier arrival slots (times kept)
        for slot, source in zip(picked, reversed(picked), strict=True):
            out[slot] = _copy(frames[source], timestamp=frames[slot].timestamp)
        return out

    def _name(self, frame: can.Message) -> str:
        return self._names.get(frame.arbitration_id, "")

    def _one(self, frame: can.Message, sender: str) -> list[can.Message]:
        name, t = self._name(frame), frame.timestamp
        history = self._history.setdefault(name, deque(maxlen=3000))
        frames = [frame]
        for i, fault in enumerate(self.faults):
            if not fault.active(t):
                if fault.kind == "freeze" and name in fault.messages:
                    self._frozen[(i, name)] = frame  # the last one before (or after) the fault
                continue
            if fault.count is not None and self.touched[i] >= fault.count:
                continue
            if fault.kind == "reorder":
                continue  # a step's frames at once: _apply
            hit = (name in fault.messages) if fault.kind in MESSAGE_KINDS else (
                fault.kind == "silence" and fault.sender == sender)
            if not hit:
                continue
            self.touched[i] += 1
            frames = [self._fault(i, fault, f, history) for f in frames]
            frames = [f for group in frames for f in group]
        history.append(frame)
        return frames

    def _fault(self, i: int, fault: Fault, frame: can.Message,
               history: deque[can.Message]) -> list[can.Message]:
        kind, name = fault.kind, self._name(frame)
        if kind in ("drop", "silence"):
            self.dropped += 1
            return []
        if kind == "delay":
            self._held.append(_copy(frame, timestamp=frame.timestamp + fault.value))
            return []
        if kind == "duplicate":
            return [frame, _copy(frame)]
        if kind == "corrupt":
            data = bytearray(frame.data)
            data[fault.byte % len(data)] ^= 0xFF
            return [_copy(frame, data=bytes(data))]
        if kind == "freeze":
            old = self._frozen.get((i, name))
            return [frame] if old is None else [_copy(frame, data=bytes(old.data))]
        if kind == "replay":
            old = next((f for f in reversed(history)
                        if f.timestamp <= frame.timestamp - fault.value + 1e-9), None)
            return [frame] if old is None else [_copy(frame, data=bytes(old.data))]
        if kind in ("stuck", "bias"):
            decoded = self._db.decode(frame)
            if isinstance(decoded, Rejected):
                return [frame]
            spec, values, counter = decoded
            if kind == "stuck":
                values[fault.signal] = self._stuck.setdefault(i, values[fault.signal])
            else:
                low, high = self._db.signal_range(name, fault.signal)
                values[fault.signal] = min(max(values[fault.signal] + fault.value, low), high)
            return [_copy(frame, data=self._db.encode(spec.name, values, counter))]
        return [frame]

    # ---- a third sender
    def intruder_frames(self, step_start_s: float, step_s: float) -> list[can.Message]:
        """A third sender's frames stamped in ``(step_start_s, step_s]`` [s]."""
        out: list[can.Message] = []
        for i, fault in enumerate(self.faults):
            if fault.kind == "babble":
                for t in self._ticks(i, fault, 1.0 / fault.value, step_start_s, step_s):
                    data = bytes(self._rng.integers(0, 256, 8, dtype=np.uint8))
                    out.append(can.Message(arbitration_id=fault.frame_id, data=data,
                                           is_extended_id=False, timestamp=t,
                                           channel="intruder"))
            elif fault.kind in FORGE_KINDS:
                sender = self._intruder if fault.kind == "forge" else self._keyed_intruder
                name = fault.messages[0] if fault.messages else FORGED[0]
                period = self._db.spec(name).cycle_time_s or FORGE_PERIOD_S
                for t in self._ticks(i, fault, period, step_start_s, step_s):
                    out.extend(sender.sync_frames(name, timestamp=t))
                    out.append(sender.pack(name, self._forged(name, fault.value), timestamp=t))
        return sorted(out, key=lambda f: f.timestamp)

    def _forged(self, name: str, value: float) -> dict[str, float]:
        """What a forger puts in its next frame of ``name`` (module docstring)."""
        if name == "DriverRequest":
            return {"EngageRequest": 0, "BrakePressed": 0, "DriverSteerTorque": value}
        step = FORGE_RATE_RADPS * FORGE_PERIOD_S
        self._forge_angle += min(max(math.radians(value) - self._forge_angle, -step), step)
        return {"SteerEnable": 1, "SteerAngleCmd": self._forge_angle}

    def _ticks(self, i: int, fault: Fault, period_s: float, step_start_s: float,
               step_s: float) -> list[float]:
        """Fault ``i``'s send times in ``(step_start_s, step_s]``: ``at_s + n period_s`` while
        the fault lasts, each worked out from n (a sum of periods would drift past the step's
        end, and a frame stamped after the cycle that hears it is a clock gone back)."""
        times = []
        n = self._next_tick.get(i, 0)
        while True:
            t = fault.at_s + n * period_s
            if t > step_s or not fault.active(t):
                break
            if t > step_start_s:
                times.append(t)
                self.touched[i] += 1
            n += 1
        self._next_tick[i] = n
        return times

def _copy(frame: can.Message, **changes: Any) -> can.Message:
    fields = {"arbitration_id": frame.arbitration_id, "is_extended_id": frame.is_extended_id,
              "data": bytes(frame.data), "dlc": frame.dlc, "timestamp": frame.timestamp,
              "channel": frame.channel}
    fields.update(changes)
    if "data" in changes:
        fields["dlc"] = len(fields["data"])
    return can.Message(**fields)
