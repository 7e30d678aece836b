"""CRC-8 SAE J1850 and the end-to-end protection of AUTOSAR E2E profile 1.

Frame layout used on this bus (see ``vehicle.dbc``): byte 0 is the CRC, the low nibble of byte 1
is the 4-bit alive counter. The CRC is profile 1's: the J1850 polynomial 0x1D computed over the
16-bit data ID (low byte, then high byte; DataIDMode BOTH) followed by the data bytes after the
CRC byte. Profile 1 runs the AUTOSAR CRC routine with start value 0xFF on a non-first call and
XORs the result with 0xFF, which makes the effective register start at 0x00 with no final XOR;
that is what :func:`e2e_p01_crc` computes.

Deviation from profile 1, decided for this bus: the alive counter uses the whole nibble, 0..15,
wrapping from 15 to 0 (profile 1 counts 0..14 and reserves 15).
"""

from __future__ import annotations

COUNTER_MODULUS = 16


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_J1850_TABLE = _make_table(0x1D)


def crc8_sae_j1850(data: bytes, init: int = 0xFF, xor_out: int = 0xFF) -> int:
    """CRC-8 SAE J1850 (polynomial 0x1D, not reflected).

    The defaults are the standard parameters (check value 0x4B for ``b"123456789"``).
    """
    crc = init
    for byte in data:
        crc = _J1850_TABLE[crc ^ byte]
    return crc ^ xor_out


def e2e_p01_crc(data_id: int, payload: bytes) -> int:
    """Profile 1 CRC over the data ID (low, high byte) and ``payload`` (the bytes after the CRC)."""
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"E2E data ID must be 0..65535, got {data_id}")
    head = bytes((data_id & 0xFF, data_id >> 8))
    return crc8_sae_j1850(head + bytes(payload), init=0x00, xor_out=0x00)


def counter_delta(previous: int, current: int) -> int:
    """How far the alive counter advanced, modulo the counter range (0 means repeated)."""
    return (current - previous) % COUNTER_MODULUS
