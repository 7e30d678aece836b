"""Authenticated frames in the manner of AUTOSAR SecOC: who may steer, not only what arrived.

E2E (:mod:`dbc.e2e`) tells a corrupted or lost frame from a good one, but anyone on the bus can
compute its CRC. A secured message (``vehicle.dbc``: the signals ``SecOC_Freshness`` and
``SecOC_MAC``) also carries a message authentication code that only a holder of the key can
compute:

* the MAC is AES-128-CMAC (RFC 4493), truncated to its 24 most significant bits, over the
  message's data ID (its E2EDataID, 2 bytes big-endian), the frame's bytes 1..7 with the MAC
  field zero (the payload, the E2E counter and the freshness byte), and the 32-bit freshness
  value (big-endian);
* the freshness value counts the sender's frames of that message; the frame carries its low
  8 bits, and the receiver keeps the full value of the last frame it accepted. A frame is
  accepted only if its MAC verifies with the next value whose low 8 bits match, so each value is
  accepted once: a replayed frame fails (told apart as a replay when it verifies with a value
  used in the last :data:`REPLAY_LOOKBACK_BLOCKS` blocks of 256);
* a receiver that has not heard the sender yet, or that lost more than 255 frames, learns the
  freshness from the sync message (``SecOCFreshnessOf`` names the message it serves): its
  ``SecOC_FreshnessHigh`` is the next frame's value without the low 8 bits, authenticated the
  same way. A sync older than what the receiver has accepted changes nothing, so a replayed sync
  cannot take the freshness back.

What this does not do: it does not stop a flood (a frame that fails costs the receiver a CMAC and
is dropped), it does not hide anything (nothing is encrypted), and a sender that holds the key is
the controller as far as the receiver can tell. Loss and corruption are still E2E's: the CRC and
the alive counter are checked as before, after the MAC, so a forged frame never moves the
receiver's counter and costs the genuine sender nothing.

A key is 16 bytes, kept as 32 hex digits in a file that only its owner may read
(:func:`read_key` refuses one readable or writable by group or others, as ssh does). The
freshness must never repeat under one key: a sender that restarts continues from a value it
reserved in a file (:class:`FreshnessReservation`); without one it starts at 0, which a
receiver that heard it before refuses until that receiver restarts without a record of what
it took (the harness makes a fresh key per run instead). A receiver that restarts forgets what
it took, and could then be synchronised by a replayed sync and fed the frames after it, unless
it keeps a bound on what it took in a file (:class:`AcceptedFreshness`). 2^32 frames (2.7
years of a 50 Hz message) exhaust a key: the freshness then stays at its last value, every
frame is refused as a replay, and the key must be replaced.
"""

from __future__ import annotations

import enum
import fcntl
import hashlib
import logging
import os
import secrets
import stat
from dataclasses import dataclass, field
from pathlib import Path

from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC

_log = logging.getLogger(__name__)

KEY_BYTES = 16
MAC_BITS = 24
MAC_BYTES = MAC_BITS // 8
#: bits of the freshness value the secured frame carries; the sync carries the rest
FRESHNESS_LOW_BITS = 8
FRESHNESS_BITS = 32
FRESHNESS_MAX = (1 << FRESHNESS_BITS) - 1
_LOW_MASK = (1 << FRESHNESS_LOW_BITS) - 1

FRESHNESS_SIGNAL = "SecOC_Freshness"
FRESHNESS_HIGH_SIGNAL = "SecOC_FreshnessHigh"
MAC_SIGNAL = "SecOC_MAC"
SECOC_SIGNALS = (FRESHNESS_SIGNAL, FRESHNESS_HIGH_SIGNAL, MAC_SIGNAL)
#: the DBC message attribute of a sync message: the frame id of the message it serves
FRESHNESS_OF_ATTRIBUTE = "SecOCFreshnessOf"
#: a frame that fails is told apart as a replay if it verifies with a value of the last this
#: many blocks of 256 (20 s of a 50 Hz message; older replays count as MAC failures: telling
#: them apart would cost the receiver a CMAC per block)
REPLAY_LOOKBACK_BLOCKS = 4


class KeyFileError(ValueError):
    """A key file that cannot be used; the message names the file and what is wrong."""


class FreshnessError(ValueError):
    """A sender could not reserve the freshness values it needs (see :class:`SecOcSender`)."""


def read_key(path: str | Path) -> bytes:
    """The 16-byte key in ``path`` (32 hex digits, surrounding whitespace ignored); refused if
    the file is missing, not a regular file, owned by another user than this one or root,
    readable or writable by group or others, or not a key."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise KeyFileError(f"key file {p}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"key file {p}: not a regular file")
    if st.st_uid not in (os.getuid(), 0):
        raise KeyFileError(f"key file {p}: owned by uid {st.st_uid}, neither this user "
                           f"({os.getuid()}) nor root")
    if st.st_mode & 0o077:
        raise KeyFileError(f"key file {p}: permissions {stat.S_IMODE(st.st_mode):04o} are too "
                           f"open, it must be readable by its owner only (chmod 600)")
    try:
        text = p.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise KeyFileError(f"key file {p}: cannot be read ({exc})") from None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES or len(text) != 2 * KEY_BYTES:
        raise KeyFileError(f"key file {p}: expected {2 * KEY_BYTES} hex digits (an AES-128 "
                           f"key), found {len(text)} characters")
    return key


def write_key(path: str | Path, key: bytes | None = None) -> bytes:
    """Write ``key`` (a new random one if None) to a new file ``path`` with mode 0600 and
    return it; an existing file is not overwritten (FileExistsError)."""
    key = secrets.token_bytes(KEY_BYTES) if key is None else key
    if len(key) != KEY_BYTES:
        raise ValueError(f"a key is {KEY_BYTES} bytes, got {len(key)}")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(key.hex() + "\n")
    return key


class Authenticator:
    """The truncated CMAC of one key (module docstring); stateless."""

    def __init__(self, key: bytes) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"a key is {KEY_BYTES} bytes, got {len(key)}")
        # the key schedule once; each MAC starts from a copy of it
        self._keyed = CMAC(algorithms.AES(key))

    def mac(self, data_id: int, authentic: bytes, freshness: int) -> int:
        """The 24-bit MAC of ``authentic`` (the frame's bytes 1..7, MAC field zero) under the
        data ID and the full ``freshness`` value."""
        c = self._keyed.copy()
        c.update(data_id.to_bytes(2, "big") + authentic
                 + freshness.to_bytes(FRESHNESS_BITS // 8, "big"))
        return int.from_bytes(c.finalize()[:MAC_BYTES], "big")


class Verdict(enum.Enum):
    """What the receiver made of a secured or sync frame."""

    ACCEPTED = "accepted"
    #: a sync that tells the receiver nothing new (a periodic one, or a replayed old one)
    SYNC_NOT_NEWER = "sync_not_newer"
    NOT_SYNCHRONIZED = "not_synchronized"
    MAC_FAILED = "mac_failed"
    REPLAYED = "replayed"
    #: the receiver cannot record what it accepts (:class:`AcceptedFreshness`): it takes nothing
    NOT_RECORDED = "not_recorded"


def _write_synced(path: Path, text: str) -> None:
    """Replace ``path`` with ``text`` atomically (mode 0600), the file and the rename synced:
    after a crash or a power cut it holds either the old text or the new one."""
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    # the rename itself survives a power cut only once the directory is synced
    directory = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(directory)
    finally:
        os.close(directory)


@dataclass
class FreshnessReservation:
    """The freshness values a sender may use, reserved in a file so that a restart never
    reuses one: the file holds the first value not yet handed out; each reservation takes
    ``block`` values and writes the file (atomically, synced) before they are used."""

    path: Path
    block: int = 1 << 16

    def reserve(self) -> tuple[int, int]:
        """[start, end) of a new block of values; raises ValueError for a file that does not
        hold a freshness value or whose key is used up, OSError if it cannot be written. Two
        processes reserving at once take one block each (the file is locked meanwhile)."""
        with open(self.path.with_name(self.path.name + ".lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            start = self._stored()
            if start >= FRESHNESS_MAX:
                raise ValueError(f"freshness file {self.path}: every freshness value of this "
                                 f"key has been used; replace the key (and this file)")
            end = min(start + self.block, FRESHNESS_MAX)
            _write_synced(self.path, f"{end}\n")
        return start, end

    def _stored(self) -> int:
        """The first value not handed out yet (0 without a file)."""
        if not self.path.exists():
            return 0
        text = self.path.read_bytes().decode("ascii", errors="replace").strip()
        if not text.isdigit() or int(text) > FRESHNESS_MAX:
            raise ValueError(f"freshness file {self.path}: expected a whole number in "
                             f"[0, {FRESHNESS_MAX}], found {text[:40]!r}")
        return int(text)


@dataclass
class SecOcSender:
    """A sender's side: the key and, per secured message, the next freshness value.

    With a ``reservation`` the values come from its file block by block; without one each
    message starts at ``first_freshness``. A block that cannot be reserved raises
    :class:`FreshnessError` once and leaves the sender failed (``failure`` says why): from
    then on every frame carries the last value, which a receiver refuses, and nothing raises,
    so the node around it can fault and still send its last frames."""

    key: bytes
    reservation: FreshnessReservation | None = None
    first_freshness: int = 0
    authenticator: Authenticator = field(init=False, repr=False)
    failure: str | None = field(default=None, init=False)
    _next: dict[str, int] = field(default_factory=dict, repr=False)
    _end: dict[str, int] = field(default_factory=dict, repr=False)
    _synced: set[str] = field(default_factory=set, repr=False)

    def __post_init__(self) -> None:
        self.authenticator = Authenticator(self.key)

    def peek(self, name: str) -> int:
        """The freshness value the next frame of ``name`` will carry."""
        if self.failure is not None:
            return FRESHNESS_MAX
        if name not in self._next:
            self._next[name], self._end[name] = (
                self._reserve(self.reservation) if self.reservation is not None
                else (self.first_freshness, FRESHNESS_MAX))
        return self._next[name]

    def _reserve(self, reservation: FreshnessReservation) -> tuple[int, int]:
        try:
            return reservation.reserve()
        except (OSError, ValueError) as exc:
            self.failure = f"cannot reserve freshness: {exc}"
            raise FreshnessError(self.failure) from exc

    def take(self, name: str) -> int:
        """The next frame's freshness value, used up (it stays at the maximum when a key is
        exhausted, or the sender failed: the receiver then refuses every frame)."""
        value = self.peek(name)
        nxt = min(value + 1, FRESHNESS_MAX)
        reservation = self.reservation
        if nxt >= self._end[name] and reservation is not None and nxt < FRESHNESS_MAX:
            start, self._end[name] = self._reserve(reservation)
            nxt = max(nxt, start)
        self._next[name] = nxt
        return value

    def take_sync(self, name: str, every_frames: int) -> bool:
        """Whether a sync should go before the next frame of ``name`` (before the first one
        this sender sends, wherever its freshness starts, and before every value that is a
        multiple of ``every_frames``); asked once per frame."""
        due = name not in self._synced or self.peek(name) % every_frames == 0
        self._synced.add(name)
        return due and self.failure is None


def key_id(key: bytes) -> str:
    """A name for ``key`` that a file may hold without giving the key away: the first 64 bits of
    SHA-256 over a label and the key, as hex."""
    return hashlib.sha256(b"tubesteer SecOC key id\x00" + key).hexdigest()[:16]


class AcceptedFreshness:
    """A bound, kept in a file across a receiver's restarts, on the freshness it has accepted:
    per key and secured message, a value above every one it took a frame of.

    The receiver writes the bound (atomically, synced) ``ahead`` values beyond a frame's before
    it takes the first frame at or past the bound it has, so once every ``ahead`` frames of a
    message (every 0.32 s of a 50 Hz message at the default 16), never in between. Started
    again with it, the receiver takes only frames from the bound on, so no frame it took before
    is taken again, from this session or an earlier one. (Frames it never took, sent while it
    was down, are as new to it as to a receiver that joins late: taken until the genuine
    sender's next frame or sync overtakes them.) The sender it was hearing, which carries on,
    is taken again after at most ``ahead`` - 1 of its frames, without a sync if it got less
    than a block past the bound meanwhile; one that started again from its own reserved
    freshness is taken at its next sync.

    Each key's bounds are its own (a new key's sender starts at 0 and is taken; a start with a
    wrong key takes nothing of the right key's record away), and a write keeps every other
    line of the file, under a lock beside it: receivers may share one file. The file holds one
    line per key and message, ``KEY_ID NAME BOUND`` (:func:`key_id`); a missing file is an
    empty record."""

    def __init__(self, path: str | Path, ahead: int = 16) -> None:
        if not 1 <= ahead <= 1 << FRESHNESS_LOW_BITS:
            raise ValueError(f"ahead must be in [1, {1 << FRESHNESS_LOW_BITS}] (a bound further "
                             f"ahead than a block is not reached by the frame it follows), "
                             f"got {ahead}")
        self.path = Path(path)
        self.ahead = ahead
        self.key_id: str | None = None
        #: the bounds of the key opened (:meth:`open_for`), by message
        self.bounds: dict[str, int] = {}
        self._read()  # a file that does not hold a record is refused now

    def _read(self) -> dict[tuple[str, str], int]:
        """Every bound in the file, by (key id, message); ValueError (naming the file and the
        line) for one that does not hold a record, OSError for one that cannot be read."""
        if not self.path.exists():
            return {}
        text = self.path.read_bytes().decode("ascii", errors="replace")
        found: dict[tuple[str, str], int] = {}
        for number, line in enumerate(text.splitlines(), start=1):
            fields = line.split()
            if (len(fields) != 3 or len(fields[0]) != 16
                    or not all(c in "0123456789abcdef" for c in fields[0])
                    or not fields[1].isidentifier() or not fields[2].isdigit()
                    or int(fields[2]) > FRESHNESS_MAX + 1 or (fields[0], fields[1]) in found):
                raise ValueError(f"accepted-freshness file {self.path}, line {number}: expected "
                                 f"a key id, a message name and a freshness value, each key and "
                                 f"name once, found {line[:60]!r}")
            found[(fields[0], fields[1])] = int(fields[2])
        return found

    def held(self, key: str) -> dict[str, int]:
        """The bounds the file holds now for the key whose :func:`key_id` is ``key``."""
        return {n: v for (k, n), v in self._read().items() if k == key}

    def open_for(self, key: str) -> None:
        """Take the bounds of the key whose :func:`key_id` is ``key``, and write the record now
        (as it is), so that a file that cannot be written is refused at the start (OSError),
        not at the first frame."""
        try:
            self.bounds = self._update(key, {})
        except OSError as exc:
            raise OSError(f"accepted-freshness file {self.path}: cannot be written "
                          f"({exc.strerror or exc})") from None
        self.key_id = key

    def admits(self, name: str, freshness: int) -> bool:
        """Whether a frame of ``name`` with ``freshness`` is below the bound on record."""
        return freshness < self.bounds.get(name, 0)

    def advance(self, name: str, freshness: int) -> None:
        """Move the bound of ``name`` to ``ahead`` values past ``freshness``, in the file first;
        OSError if it cannot be written (the record then is as it was)."""
        if self.key_id is None:
            raise ValueError("AcceptedFreshness.advance before open_for: the record names no key")
        bound = min(freshness + self.ahead, FRESHNESS_MAX + 1)
        self.bounds = self._update(self.key_id, {name: bound})

    def _update(self, key: str, bounds: dict[str, int]) -> dict[str, int]:
        """Raise ``key``'s ``bounds`` in the file (a bound never goes down), keeping every
        other line; ``key``'s bounds as the file then holds them."""
        with open(self.path.with_name(self.path.name + ".lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            record = self._read()
            for name, bound in bounds.items():
                record[(key, name)] = max(record.get((key, name), 0), bound)
            _write_synced(self.path, "".join(f"{k} {n} {v}\n"
                                             for (k, n), v in sorted(record.items())))
        return {n: v for (k, n), v in record.items() if k == key}


@dataclass
class SecOcReceiver:
    """A receiver's side: the key and, per secured message, the full freshness value of the
    last frame accepted (None until a sync has been heard).

    With a ``record`` (:class:`AcceptedFreshness`) a restart does not take it back: it starts
    where the record's bounds say, as if it had taken a frame just below each. A record that
    cannot be written leaves the receiver failed (``failure`` says why): it refuses every frame
    from then on (:attr:`Verdict.NOT_RECORDED`) and nothing raises."""

    key: bytes
    record: AcceptedFreshness | None = None
    authenticator: Authenticator = field(init=False, repr=False)
    failure: str | None = field(default=None, init=False)
    _latest: dict[str, int] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self.authenticator = Authenticator(self.key)
        if self.record is not None:
            self.record.open_for(key_id(self.key))  # OSError: the file cannot be written
        self.reset()

    def latest(self, name: str) -> int | None:
        """The freshness of the last accepted frame of ``name`` (block start - 1 after a sync,
        the record's bound - 1 after a start with one), or None before the first sync."""
        return self._latest.get(name)

    def reset(self) -> None:
        """Forget every sender, back to what the record holds (nothing without one)."""
        self._latest = ({} if self.record is None
                        else {name: bound - 1 for name, bound in self.record.bounds.items()})

    def verify(self, name: str, data_id: int, authentic: bytes, low: int, mac: int) -> Verdict:
        """A secured frame of ``name`` with freshness byte ``low`` and MAC ``mac``; accepting it
        advances the freshness."""
        if self.failure is not None:
            return Verdict.NOT_RECORDED
        latest = self._latest.get(name)
        if latest is None:
            return Verdict.NOT_SYNCHRONIZED
        candidate = (latest & ~_LOW_MASK) | low
        if candidate <= latest:
            candidate += 1 << FRESHNESS_LOW_BITS
        mac_of = self.authenticator.mac
        if candidate <= FRESHNESS_MAX and mac == mac_of(data_id, authentic, candidate):
            if not self._recorded(name, candidate):
                return Verdict.NOT_RECORDED
            self._latest[name] = candidate
            return Verdict.ACCEPTED
        for back in range(1, REPLAY_LOOKBACK_BLOCKS + 1):
            used = candidate - (back << FRESHNESS_LOW_BITS)
            if used < 0:
                break
            if mac == mac_of(data_id, authentic, used):
                return Verdict.REPLAYED
        return Verdict.MAC_FAILED

    def verify_sync(self, name: str, data_id: int, authentic: bytes, high: int,
                    mac: int) -> Verdict:
        """A sync for ``name`` saying its next frame's freshness is ``high`` << 8 or more.

        Taking it, the receiver expects that block: until the first frame after it, a replay of
        a frame of the same block sent before the sync (at most 255 frames old) would pass; a
        receiver that has accepted a frame refuses every older one."""
        start = high << FRESHNESS_LOW_BITS
        if mac != self.authenticator.mac(data_id, authentic, start):
            return Verdict.MAC_FAILED
        latest = self._latest.get(name)
        if latest is not None and start <= latest:
            return Verdict.SYNC_NOT_NEWER
        self._latest[name] = start - 1
        return Verdict.ACCEPTED

    def _recorded(self, name: str, freshness: int) -> bool:
        """Whether a frame of ``name`` with ``freshness`` may be taken: it is below the record's
        bound (moved ahead now if it is not)."""
        record = self.record
        if record is None or record.admits(name, freshness):
            return True
        try:
            record.advance(name, freshness)
        except (OSError, ValueError) as exc:  # ValueError: the file no longer holds a record
            self.failure = f"cannot record the accepted freshness: {exc}"
            _log.error("%s; every secured frame is refused from now on", self.failure)
            return False
        return True
