"""Where a DBC message keeps its SecOC fields (:mod:`dbc.secoc`), and filling, signing and
checking them in a frame's bytes.

A secured message has ``SecOC_Freshness`` (the freshness value's low 8 bits) and ``SecOC_MAC``;
a sync has ``SecOC_FreshnessHigh`` and ``SecOC_MAC`` and the message attribute
``SecOCFreshnessOf`` naming the secured message it serves. Each field is a byte-aligned,
little-endian, unsigned raw field, so that the MAC is written into and read from the bytes
directly, after cantools has packed the rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import cantools

from dbc.secoc import (
    FRESHNESS_BITS,
    FRESHNESS_HIGH_SIGNAL,
    FRESHNESS_LOW_BITS,
    FRESHNESS_OF_ATTRIBUTE,
    FRESHNESS_SIGNAL,
    MAC_BITS,
    MAC_SIGNAL,
    Authenticator,
    SecOcReceiver,
    Verdict,
)


@dataclass(frozen=True)
class SecOcLayout:
    """The byte ranges [start, stop) of a secured or sync message's freshness field (for a
    sync, the freshness's high part) and MAC; ``serves`` is the secured message a sync is for
    (None for a secured message)."""

    freshness: tuple[int, int]
    mac: tuple[int, int]
    serves: str | None = None

    def fields(self, freshness: int) -> tuple[dict[str, int], int]:
        """The raw values of the SecOC signals of a frame with ``freshness`` (the MAC zero, to
        be signed), and the freshness value its MAC is computed with."""
        if self.serves is None:
            return {FRESHNESS_SIGNAL: freshness & ((1 << FRESHNESS_LOW_BITS) - 1),
                    MAC_SIGNAL: 0}, freshness
        high = freshness >> FRESHNESS_LOW_BITS
        return {FRESHNESS_HIGH_SIGNAL: high, MAC_SIGNAL: 0}, high << FRESHNESS_LOW_BITS

    def sign(self, data: bytearray, authenticator: Authenticator, data_id: int,
             freshness: int) -> None:
        """Write the MAC of the packed frame ``data`` (its MAC field zero) into it."""
        start, stop = self.mac
        mac = authenticator.mac(data_id, bytes(data[1:]), freshness)
        data[start:stop] = mac.to_bytes(stop - start, "little")

    def verify(self, receiver: SecOcReceiver, name: str, data_id: int, data: bytes) -> Verdict:
        """The receiver's verdict on the frame ``data`` of the message ``name``."""
        (f0, f1), (m0, m1) = self.freshness, self.mac
        mac = int.from_bytes(data[m0:m1], "little")
        authentic = data[1:m0] + bytes(m1 - m0) + data[m1:]
        fresh = int.from_bytes(data[f0:f1], "little")
        if self.serves is not None:
            return receiver.verify_sync(self.serves, data_id, authentic, fresh, mac)
        return receiver.verify(name, data_id, authentic, fresh, mac)


def _byte_field(message: cantools.database.Message, name: str, bits: int) -> tuple[int, int]:
    """The byte range of a SecOC field, which must be a byte-aligned little-endian unsigned
    raw field of ``bits`` bits."""
    sig = message.get_signal_by_name(name)
    if (sig.length != bits or sig.start % 8 or sig.byte_order != "little_endian"
            or sig.is_signed or sig.scale != 1 or sig.offset != 0):
        raise ValueError(f"message {message.name}: {name} must be an unsigned little-endian "
                         f"field of {bits} bits starting on a byte, scale 1")
    return sig.start // 8, sig.start // 8 + bits // 8


def secoc_layout(db: cantools.database.Database, message: cantools.database.Message,
                 serves_id: int | None) -> SecOcLayout | None:
    """The SecOC fields of ``message``, checked (``serves_id``: its ``SecOCFreshnessOf``
    attribute); None for a message without; a ValueError naming the message and field."""
    names = {s.name for s in message.signals}
    if serves_id:  # 0, the attribute's default, and None: not a sync
        served = next((m for m in db.messages if m.frame_id == serves_id), None)
        if served is None or FRESHNESS_SIGNAL not in {s.name for s in served.signals}:
            raise ValueError(f"message {message.name}: {FRESHNESS_OF_ATTRIBUTE} {serves_id} is "
                             f"not a secured message of the DBC")
        if not {FRESHNESS_HIGH_SIGNAL, MAC_SIGNAL} <= names:
            raise ValueError(f"message {message.name}: a sync needs the signals "
                             f"{FRESHNESS_HIGH_SIGNAL} and {MAC_SIGNAL}")
        return SecOcLayout(
            _byte_field(message, FRESHNESS_HIGH_SIGNAL, FRESHNESS_BITS - FRESHNESS_LOW_BITS),
            _byte_field(message, MAC_SIGNAL, MAC_BITS), served.name)
    if FRESHNESS_SIGNAL in names or MAC_SIGNAL in names:
        if not {FRESHNESS_SIGNAL, MAC_SIGNAL} <= names:
            raise ValueError(f"message {message.name}: a secured message needs the signals "
                             f"{FRESHNESS_SIGNAL} and {MAC_SIGNAL}")
        return SecOcLayout(_byte_field(message, FRESHNESS_SIGNAL, FRESHNESS_LOW_BITS),
                           _byte_field(message, MAC_SIGNAL, MAC_BITS))
    return None
