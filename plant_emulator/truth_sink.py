"""The side channel of the plant's ground truth: a JSON-lines file or UDP datagrams.

One JSON object per :class:`plant_emulator.ground_truth.GroundTruth` sample; never on the
vehicle bus.
"""

from __future__ import annotations

import ipaddress
import socket
from pathlib import Path
from typing import IO, Protocol

from plant_emulator.ground_truth import GroundTruth


class TruthSink(Protocol):
    """Where the shells write ground-truth samples."""

    def write(self, sample: GroundTruth) -> None: ...

    def close(self) -> None: ...


class JsonLinesTruthSink:
    """One JSON object per line in a file (truncated at open), line-buffered so that a reader
    following the file sees every sample as it is written."""

    def __init__(self, path: str | Path) -> None:
        # The sink owns the file for its lifetime; close() closes it.
        self._fh: IO[str] = Path(path).open("w", encoding="utf-8", buffering=1)  # noqa: SIM115

    def write(self, sample: GroundTruth) -> None:
        self._fh.write(sample.to_json() + "\n")

    def close(self) -> None:
        self._fh.close()


class UdpTruthSink:
    """One JSON object per datagram to a unicast address (multicast and broadcast refused)."""

    def __init__(self, host: str, port: int) -> None:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        family, _, _, _, address = infos[0]
        ip = ipaddress.ip_address(address[0])
        if ip.is_multicast or str(ip) == "255.255.255.255":
            raise ValueError(f"truth address {host}:{port} is multicast or broadcast; "
                             "give a unicast address such as 127.0.0.1")
        self._address = address
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        self.send_errors = 0

    def write(self, sample: GroundTruth) -> None:
        try:
            self._sock.sendto(sample.to_json().encode(), self._address)
        except OSError:
            self.send_errors += 1  # nobody listening must not stop the car

    def close(self) -> None:
        self._sock.close()


def open_truth_sink(spec: str) -> TruthSink:
    """``udp://HOST:PORT`` for datagrams, anything else is a JSON-lines file path."""
    if spec.startswith("udp://"):
        host, sep, port = spec[len("udp://"):].rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"truth address {spec!r} is not udp://HOST:PORT")
        return UdpTruthSink(host.strip("[]"), int(port))
    return JsonLinesTruthSink(spec)
