"""systemd's service notification protocol (sd_notify(3)), for a node run as a ``Type=notify``
service.

The protocol is one datagram of newline-separated ``KEY=VALUE`` lines to the unix socket that
systemd names in ``NOTIFY_SOCKET`` (a path, or an abstract address starting with ``@``). The node
says READY=1 once the bus is open and the design is built, WATCHDOG=1 while its cycles keep
their deadlines (systemd restarts it when they stop for ``WatchdogSec=``), STATUS= with its mode,
and STOPPING=1 on the way out. Outside systemd (no ``NOTIFY_SOCKET``) every call does nothing.

A failed send never reaches the caller and never waits: the node keeps steering whether or not
systemd hears it. The socket is non-blocking, so a manager that does not read (a full queue: the
kernel keeps ``net.unix.max_dgram_qlen`` datagrams, 10 by default) costs a dropped message, not
a stalled control loop. Failures are counted in :attr:`Notifier.failures` and logged once.
"""

from __future__ import annotations

import logging
import math
import os
import socket

log = logging.getLogger(__name__)


class Notifier:
    """The service manager's notification socket, or nothing when there is none."""

    def __init__(self, address: str | None = None,
                 watchdog_usec: str | None = None) -> None:
        """``address``: the socket (default: ``$NOTIFY_SOCKET``); ``watchdog_usec``: the
        watchdog timeout systemd set in microseconds (default: ``$WATCHDOG_USEC``)."""
        address = os.environ.get("NOTIFY_SOCKET") if address is None else address
        if address and address.startswith("@"):
            address = "\0" + address[1:]  # Linux's abstract namespace
        self._address = address or None
        self._socket: socket.socket | None = None
        self.failures = 0
        usec = os.environ.get("WATCHDOG_USEC") if watchdog_usec is None else watchdog_usec
        self.watchdog_timeout_s = _positive_seconds(usec)

    @property
    def enabled(self) -> bool:
        """Whether a service manager listens."""
        return self._address is not None

    @property
    def watchdog_interval_s(self) -> float:
        """How often to send WATCHDOG=1 [s]: half the timeout, as sd_watchdog_enabled(3)
        advises; inf without a watchdog."""
        return self.watchdog_timeout_s / 2.0

    def ready(self, status: str = "") -> None:
        if status:
            self.notify(READY="1", STATUS=status)
        else:
            self.notify(READY="1")

    def watchdog(self) -> None:
        self.notify(WATCHDOG="1")

    def status(self, text: str) -> None:
        self.notify(STATUS=text)

    def stopping(self) -> None:
        self.notify(STOPPING="1")

    def notify(self, **fields: str) -> bool:
        """Send ``KEY=VALUE`` lines in one datagram; True if sent (False without a manager or
        when the send failed)."""
        if self._address is None:
            return False
        for key, value in fields.items():
            if "\n" in value:
                raise ValueError(f"sd_notify: {key} must be one line, got {value!r}")
        message = "\n".join(f"{k}={v}" for k, v in fields.items()).encode()
        try:
            if self._socket is None:
                self._socket = socket.socket(
                    socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK)
            self._socket.sendto(message, self._address)
        except OSError as exc:
            self.failures += 1
            if self.failures == 1:
                log.warning("sd_notify to %r failed: %s (further failures not logged)",
                            self._address, exc)
            return False
        return True

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None


def _positive_seconds(usec: str | None) -> float:
    """``WATCHDOG_USEC`` as seconds; inf when unset, not a number or not positive."""
    if not usec:
        return math.inf
    try:
        value = int(usec)
    except ValueError:
        log.warning("WATCHDOG_USEC=%r is not an integer: no watchdog", usec)
        return math.inf
    return value / 1e6 if value > 0 else math.inf


class ServiceReport:
    """What the node's loop tells systemd each cycle: WATCHDOG=1 every
    :attr:`Notifier.watchdog_interval_s` while the cycles keep their deadlines, and STATUS=
    with the mode whenever it changes.

    "Keeping the deadlines" is counted over each watchdog interval: at least
    ``min_cycle_share`` of the cycles the period allows in it ran. A loop that stalls or falls
    behind stops pinging, and systemd restarts the node after ``WatchdogSec=``; a single host
    stall of tens of milliseconds costs a few cycles of an interval, not the ping.
    """

    def __init__(self, notifier: Notifier, period_s: float, min_cycle_share: float = 0.9) -> None:
        self.notifier = notifier
        self.period_s = period_s
        self.min_cycle_share = min_cycle_share
        self.pings = 0
        self.withheld = 0
        self._mode: str | None = None
        self._since_s: float | None = None
        self._cycles = 0

    def on_cycle(self, now_s: float, mode: str) -> None:
        """One loop cycle ran at ``now_s`` [s, monotonic] with the node in ``mode``."""
        if mode != self._mode:
            self._mode = mode
            self.notifier.status(mode)
        interval = self.notifier.watchdog_interval_s
        if not math.isfinite(interval):
            return
        if self._since_s is None:
            self._since_s, self._cycles = now_s, 0
            return
        self._cycles += 1
        elapsed = now_s - self._since_s
        if elapsed < interval:
            return
        if self._cycles >= self.min_cycle_share * elapsed / self.period_s:
            self.notifier.watchdog()
            self.pings += 1
        else:
            self.withheld += 1
        self._since_s, self._cycles = now_s, 0
