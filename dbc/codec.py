"""The bus contract as code: pack a message by name, check and unpack a received frame.

Both nodes use this module. It wraps the cantools database of ``vehicle.dbc`` and adds the
end-to-end protection of :mod:`dbc.e2e`:

* :class:`VehicleDatabase` is stateless: ``encode`` turns physical values and a counter into the
  protected bytes, ``decode`` checks id, frame type, length, CRC and signal ranges.
* :class:`Sender` owns the alive counter of each message it sends.
* :class:`Receiver` owns the last counter seen from each sender and rejects a repeated counter or
  one that advanced by more than the message's ``E2EMaxDeltaCounter``.
* A secured message (:mod:`dbc.secoc`) also carries a MAC and a freshness value: a
  :class:`Sender` with a key fills them in, a :class:`Receiver` with a key checks them before the
  counter (a forged frame never moves the counter), and refuses a frame that fails.

Nothing here raises on bad bytes from the bus: a frame that fails a check comes back as a
:class:`Rejected` with a :class:`RejectReason` and a human-readable detail.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import can
import cantools

from dbc.e2e import COUNTER_MODULUS, counter_delta, e2e_p01_crc
from dbc.secoc import (
    FRESHNESS_OF_ATTRIBUTE,
    SECOC_SIGNALS,
    Authenticator,
    SecOcReceiver,
    SecOcSender,
    Verdict,
)
from dbc.secoc_layout import SecOcLayout, secoc_layout

CRC_SIGNAL = "E2E_CRC"
COUNTER_SIGNAL = "E2E_Counter"
E2E_SIGNALS = (CRC_SIGNAL, COUNTER_SIGNAL)


class RejectReason(enum.Enum):
    """Why a received frame was not accepted."""

    UNKNOWN_ID = "unknown_id"
    NOT_DATA_FRAME = "not_data_frame"
    WRONG_LENGTH = "wrong_length"
    BAD_CRC = "bad_crc"
    COUNTER_REPEATED = "counter_repeated"
    COUNTER_JUMPED = "counter_jumped"
    OUT_OF_RANGE = "out_of_range"
    #: secured messages (dbc.secoc): no sync heard yet, a MAC that does not verify, a frame
    #: whose freshness was used before, a receiver that cannot record what it accepts
    NOT_SYNCHRONIZED = "not_synchronized"
    MAC_FAILED = "mac_failed"
    REPLAYED = "replayed"
    NOT_RECORDED = "not_recorded"


_SECOC_REJECTIONS = {Verdict.NOT_SYNCHRONIZED: RejectReason.NOT_SYNCHRONIZED,
                     Verdict.MAC_FAILED: RejectReason.MAC_FAILED,
                     Verdict.REPLAYED: RejectReason.REPLAYED,
                     Verdict.NOT_RECORDED: RejectReason.NOT_RECORDED}
#: the reasons a frame fails authentication
SECOC_REJECTIONS = frozenset(_SECOC_REJECTIONS.values())


@dataclass(frozen=True)
class Decoded:
    """An accepted frame: its physical signal values (E2E fields excluded)."""

    name: str
    frame_id: int
    values: dict[str, float]
    counter: int
    timestamp: float
    lost_frames: int = 0


@dataclass(frozen=True)
class Rejected:
    """A frame that failed a check; ``detail`` says what was seen."""

    reason: RejectReason
    frame_id: int
    detail: str
    timestamp: float
    name: str | None = None


@dataclass(frozen=True)
class SignalSpec:
    name: str
    unit: str
    minimum: float
    maximum: float
    scale: float
    comment: str


@dataclass(frozen=True)
class MessageSpec:
    """What the DBC says of one message, in the units the nodes use."""

    name: str
    frame_id: int
    length: int
    cycle_time_s: float | None
    data_id: int
    max_delta_counter: int
    senders: tuple[str, ...]
    signals: tuple[SignalSpec, ...]
    comment: str
    #: the SecOC fields of a secured message or of a sync (None for neither)
    secoc: SecOcLayout | None = None

    # cached: every received frame's range check reads it, and the spec is frozen
    @functools.cached_property
    def payload_signals(self) -> tuple[SignalSpec, ...]:
        """The signals but the E2E CRC and counter and the SecOC fields."""
        return tuple(s for s in self.signals
                     if s.name not in E2E_SIGNALS and s.name not in SECOC_SIGNALS)


def default_dbc_path() -> Path:
    """The packaged ``vehicle.dbc``."""
    return Path(str(resources.files("dbc").joinpath("vehicle.dbc")))


def _attribute(message: cantools.database.Message, name: str) -> int | None:
    attrs = message.dbc.attributes if message.dbc is not None else {}
    if name in attrs:
        return int(attrs[name].value)
    return None


class VehicleDatabase:
    """The vehicle DBC with E2E protection; stateless."""

    def __init__(self, db: cantools.database.Database) -> None:
        self._db = db
        specs: dict[str, MessageSpec] = {}
        for m in db.messages:
            names = {s.name for s in m.signals}
            if not set(E2E_SIGNALS) <= names:
                raise ValueError(f"message {m.name} lacks the E2E signals {E2E_SIGNALS}")
            data_id = _attribute(m, "E2EDataID")
            if data_id is None:
                raise ValueError(f"message {m.name} has no E2EDataID attribute")
            max_delta = _attribute(m, "E2EMaxDeltaCounter") or 2
            secoc = secoc_layout(db, m, _attribute(m, FRESHNESS_OF_ATTRIBUTE))
            specs[m.name] = MessageSpec(
                name=m.name,
                frame_id=m.frame_id,
                length=m.length,
                cycle_time_s=m.cycle_time / 1000.0 if m.cycle_time else None,
                data_id=data_id,
                max_delta_counter=max_delta,
                senders=tuple(m.senders),
                signals=tuple(
                    SignalSpec(s.name, s.unit or "", float(s.minimum), float(s.maximum),
                               float(s.scale), s.comment or "")
                    for s in m.signals
                ),
                comment=m.comment or "",
                secoc=secoc,
            )
        self._specs = specs
        self._syncs = {s.secoc.serves: s.name for s in specs.values()
                       if s.secoc is not None and s.secoc.serves is not None}
        # every how many frames of a secured message its sync goes: the sync's cycle time over
        # the message's (worked out once: a sender asks every frame)
        self._sync_every = {name: _frames_per(specs[sync], specs[name])
                            for name, sync in self._syncs.items()}
        self._by_id = {s.frame_id: s for s in specs.values()}
        self._messages = {m.name: m for m in db.messages}
        self._range_checks = {m.name: _range_checks(m) for m in db.messages}

    @property
    def cantools(self) -> cantools.database.Database:
        return self._db

    @property
    def messages(self) -> tuple[MessageSpec, ...]:
        return tuple(self._specs.values())

    def spec(self, name: str) -> MessageSpec:
        try:
            return self._specs[name]
        except KeyError:
            raise KeyError(f"no message named {name!r} in the DBC") from None

    def spec_by_id(self, frame_id: int) -> MessageSpec | None:
        return self._by_id.get(frame_id)

    def sync_for(self, name: str) -> str | None:
        """The sync message of the secured message ``name`` (None if it has none)."""
        return self._syncs.get(name)

    def sync_every(self, name: str) -> int:
        """Every how many frames of the secured message ``name`` its sync goes out: the sync's
        cycle time over the message's (1 where either has none, or it has no sync)."""
        return self._sync_every.get(name, 1)

    def signal_range(self, message: str, signal: str) -> tuple[float, float]:
        """[min, max] of a signal in physical units."""
        for s in self.spec(message).signals:
            if s.name == signal:
                return s.minimum, s.maximum
        raise KeyError(f"message {message!r} has no signal {signal!r}")

    def encode(self, name: str, values: Mapping[str, float], counter: int, *,
               freshness: int = 0, authenticator: Authenticator | None = None) -> bytes:
        """Protected frame bytes; raises ValueError on a missing, unknown or out-of-range value.

        A secured message carries the low byte of ``freshness`` and, with an ``authenticator``,
        the MAC (without one the MAC field is zero); a sync carries ``freshness`` without its
        low byte. Other messages ignore both.

        The range check is cantools' strict one (a value within a millionth of a quantum of
        the DBC's minimum or maximum, or one of the signal's value table), done here with the
        bounds worked out once, and cantools then packs without checking again.
        """
        spec = self.spec(name)
        checks = self._range_checks[name]
        if values.keys() != checks.payload:
            given = set(values)
            missing, unknown = sorted(checks.payload - given), sorted(given - checks.payload)
            raise ValueError(f"{name}: missing signals {missing}, unknown signals {unknown}")
        for signal, low, high, conversion, choices in checks.signals:
            v = float(values[signal])
            if not math.isfinite(v):
                raise ValueError(f"{name}.{signal} is not finite: {v!r}")
            if not low <= v <= high and not (
                    choices and conversion.numeric_scaled_to_raw(v) in choices):
                side = "greater than or equal to" if v < low else "smaller than or equal to"
                limit = checks.limits[signal][0 if v < low else 1]
                raise ValueError(f'{name}: Expected signal "{signal}" value {side} {limit} in '
                                 f'message "{name}", but got {v}.')
        if not 0 <= counter < COUNTER_MODULUS:
            raise ValueError(f"{name}: counter {counter} outside 0..{COUNTER_MODULUS - 1}")
        full = dict(values)
        full[CRC_SIGNAL] = 0
        full[COUNTER_SIGNAL] = counter
        layout = spec.secoc
        if layout is not None:
            secoc_fields, mac_freshness = layout.fields(freshness)
            full.update(secoc_fields)
        try:
            data = bytearray(self._messages[name].encode(full, scaling=True, strict=False))
        except (cantools.database.EncodeError, ValueError, KeyError) as exc:
            raise ValueError(f"{name}: {exc}") from exc
        if layout is not None and authenticator is not None:
            layout.sign(data, authenticator, spec.data_id, mac_freshness)
        data[0] = e2e_p01_crc(spec.data_id, bytes(data[1:]))
        return bytes(data)

    def decode(self, msg: can.Message) -> tuple[MessageSpec, dict[str, float], int] | Rejected:
        """Stateless checks of one frame: id, frame type, length, CRC, ranges."""
        ts = float(msg.timestamp)
        spec = None if msg.is_extended_id else self._by_id.get(msg.arbitration_id)
        if spec is None:
            kind = "extended" if msg.is_extended_id else "standard"
            return Rejected(RejectReason.UNKNOWN_ID, msg.arbitration_id,
                            f"{kind} id 0x{msg.arbitration_id:X} is not in the DBC", ts)
        if msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
            return Rejected(RejectReason.NOT_DATA_FRAME, spec.frame_id,
                            "remote, error or CAN FD frame", ts, spec.name)
        data = bytes(msg.data)
        if len(data) != spec.length or msg.dlc != spec.length:
            return Rejected(RejectReason.WRONG_LENGTH, spec.frame_id,
                            f"{len(data)} bytes (dlc {msg.dlc}), expected {spec.length}", ts,
                            spec.name)
        crc = e2e_p01_crc(spec.data_id, data[1:])
        if crc != data[0]:
            return Rejected(RejectReason.BAD_CRC, spec.frame_id,
                            f"crc 0x{data[0]:02X}, computed 0x{crc:02X}", ts, spec.name)
        raw = self._messages[spec.name].decode(data, decode_choices=False, scaling=True)
        values: dict[str, float] = {}
        for s in spec.payload_signals:
            v = float(raw[s.name])
            # Half a quantum of slack: a value encoded at the limit must decode as valid.
            tol = 0.5 * s.scale
            if not (s.minimum - tol <= v <= s.maximum + tol):
                return Rejected(RejectReason.OUT_OF_RANGE, spec.frame_id,
                                f"{s.name} = {v:g} {s.unit} outside [{s.minimum:g}, "
                                f"{s.maximum:g}]", ts, spec.name)
            values[s.name] = v
        return spec, values, int(raw[COUNTER_SIGNAL])


@dataclass(frozen=True)
class _RangeChecks:
    """What cantools' strict encode checks of one message's payload signals, worked out once:
    (name, lowest, highest, conversion, raw values of the value table) per signal, with
    cantools' slack of a millionth of the scale on each bound."""

    payload: frozenset[str]
    signals: tuple[tuple[str, float, float, object, frozenset[int]], ...]
    limits: dict[str, tuple[float, float]]


def _range_checks(message: cantools.database.Message) -> _RangeChecks:
    signals = []
    limits = {}
    for s in message.signals:
        if s.name in E2E_SIGNALS or s.name in SECOC_SIGNALS:
            continue
        slack = abs(s.conversion.scale) * 1e-6
        low = -math.inf if s.minimum is None else s.minimum - slack
        high = math.inf if s.maximum is None else s.maximum + slack
        choices = frozenset(s.conversion.choices or ())
        signals.append((s.name, low, high, s.conversion, choices))
        limits[s.name] = (s.minimum, s.maximum)
    return _RangeChecks(frozenset(name for name, *_ in signals), tuple(signals), limits)


def _frames_per(sync: MessageSpec, secured: MessageSpec) -> int:
    cycle, own = sync.cycle_time_s, secured.cycle_time_s
    return max(1, round(cycle / own)) if cycle and own else 1


def load_database(path: str | Path | None = None) -> VehicleDatabase:
    """Load ``vehicle.dbc`` (or another DBC following the same E2E layout) in strict mode; a
    file cantools cannot read is a ValueError naming it."""
    try:
        db = cantools.database.load_file(str(path or default_dbc_path()), strict=True)
    except cantools.errors.Error as exc:
        raise ValueError(f"{path}: not a CAN database cantools reads ({exc})") from None
    if not isinstance(db, cantools.database.Database):
        raise ValueError(f"{path} is not a CAN database")
    return VehicleDatabase(db)


@dataclass
class Sender:
    """Packs messages by name, advancing each message's alive counter (15 wraps to 0).

    With ``authentication`` (a key) it authenticates the secured messages and sends their
    syncs (:meth:`sync_frames`); without, their freshness and MAC fields are zero."""

    db: VehicleDatabase
    channel: str | None = None
    authentication: SecOcSender | None = None
    _counters: dict[str, int] = field(default_factory=dict, repr=False)

    def next_counter(self, name: str) -> int:
        return (self._counters.get(name, -1) + 1) % COUNTER_MODULUS

    def sync_frames(self, name: str, *, timestamp: float = 0.0) -> list[can.Message]:
        """The sync that must go before the next frame of the secured message ``name``, if
        one is due (none without a key or a sync message)."""
        auth, sync = self.authentication, self.db.sync_for(name)
        if auth is None or sync is None or not auth.take_sync(name, self.db.sync_every(name)):
            return []
        return [self.pack(sync, {}, timestamp=timestamp)]

    def pack(self, name: str, values: Mapping[str, float], *,
             timestamp: float = 0.0) -> can.Message:
        counter = self.next_counter(name)
        spec = self.db.spec(name)
        auth = self.authentication
        if spec.secoc is None or auth is None:
            data = self.db.encode(name, values, counter)
        else:
            served = spec.secoc.serves
            freshness = auth.peek(served) if served is not None else auth.take(name)
            data = self.db.encode(name, values, counter, freshness=freshness,
                                  authenticator=auth.authenticator)
        self._counters[name] = counter
        return can.Message(arbitration_id=spec.frame_id, is_extended_id=False, data=data,
                           dlc=spec.length, timestamp=timestamp, channel=self.channel)


@dataclass
class _CounterState:
    counter: int
    timestamp: float


@dataclass
class Receiver:
    """Checks received frames, keeping the counter state of each sender.

    A sender is the pair (channel, arbitration id). The first frame of a sender, or the first after
    ``resync_after_cycles`` cycle times of silence, is accepted and sets the reference. A repeated
    counter is rejected; a counter that advanced by more than ``E2EMaxDeltaCounter`` is rejected
    and becomes the new reference, so the next in-sequence frame is accepted again.

    With ``authentication`` (a key) the secured messages and their syncs are verified first
    (:mod:`dbc.secoc`): a frame that fails is rejected before its counter is looked at, and a
    sync's counter is not looked at (its freshness is the stronger check). Without, their SecOC
    fields are not read.
    """

    db: VehicleDatabase
    resync_after_cycles: float = 10.0
    authentication: SecOcReceiver | None = None
    _state: dict[tuple[object, int], _CounterState] = field(default_factory=dict, repr=False)

    def reset(self) -> None:
        self._state.clear()
        if self.authentication is not None:
            self.authentication.reset()

    def check(self, msg: can.Message) -> Decoded | Rejected:
        result = self.db.decode(msg)
        if isinstance(result, Rejected):
            return result
        spec, values, counter = result
        ts = float(msg.timestamp)
        if spec.secoc is not None and self.authentication is not None:
            verdict = spec.secoc.verify(self.authentication, spec.name, spec.data_id,
                                        bytes(msg.data))
            if verdict in _SECOC_REJECTIONS:
                return Rejected(_SECOC_REJECTIONS[verdict], spec.frame_id,
                                f"SecOC: {verdict.value}", ts, spec.name)
            if spec.secoc.serves is not None:
                # a sync's freshness is its sequence check: an old one sent again changes
                # nothing, and its alive counter must not make the next genuine one refused
                return Decoded(spec.name, spec.frame_id, values, counter, ts)
        key = (msg.channel, spec.frame_id)
        prev = self._state.get(key)
        lost = 0
        if prev is not None and not self._silent_too_long(spec, prev, ts):
            delta = counter_delta(prev.counter, counter)
            if delta == 0:
                prev.timestamp = ts
                return Rejected(RejectReason.COUNTER_REPEATED, spec.frame_id,
                                f"counter {counter} repeated", ts, spec.name)
            if delta > spec.max_delta_counter:
                self._state[key] = _CounterState(counter, ts)
                return Rejected(RejectReason.COUNTER_JUMPED, spec.frame_id,
                                f"counter {prev.counter} -> {counter} (max step "
                                f"{spec.max_delta_counter})", ts, spec.name)
            lost = delta - 1
            # the sender's state updated in place, not a new object per frame
            prev.counter, prev.timestamp = counter, ts
        else:
            self._state[key] = _CounterState(counter, ts)
        return Decoded(spec.name, spec.frame_id, values, counter, ts, lost)

    def _silent_too_long(self, spec: MessageSpec, prev: _CounterState, ts: float) -> bool:
        if spec.cycle_time_s is None:
            return False
        return ts - prev.timestamp > self.resync_after_cycles * spec.cycle_time_s
