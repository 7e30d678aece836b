"""The node's systemd notifications, heard on a test-made unix datagram socket."""

from __future__ import annotations

import contextlib
import math
import socket
import uuid

import pytest

from controller.node.sd_notify import Notifier, ServiceReport


@pytest.fixture
def listener(tmp_path):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = tmp_path / "notify.sock"
    sock.bind(str(path))
    sock.settimeout(2.0)
    yield str(path), sock
    sock.close()


def test_ready_watchdog_status_and_stopping_reach_the_socket(listener) -> None:
    path, sock = listener
    n = Notifier(path, watchdog_usec="")
    assert n.enabled
    n.ready("STANDBY")
    assert sock.recv(4096) == b"READY=1\nSTATUS=STANDBY"
    n.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"
    n.status("ACTIVE")
    assert sock.recv(4096) == b"STATUS=ACTIVE"
    n.stopping()
    assert sock.recv(4096) == b"STOPPING=1"
    n.close()
    assert n.failures == 0


def test_an_abstract_address_is_reached() -> None:
    name = f"tubesteer-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    try:
        Notifier("@" + name, watchdog_usec="").ready()
        assert sock.recv(4096) == b"READY=1"
    finally:
        sock.close()


def test_without_a_manager_nothing_is_sent(monkeypatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    n = Notifier()
    assert not n.enabled
    assert n.notify(READY="1") is False
    assert n.watchdog_interval_s == math.inf


def test_a_send_that_fails_is_counted_not_raised(tmp_path) -> None:
    n = Notifier(str(tmp_path / "nobody-listens.sock"), watchdog_usec="")
    assert n.notify(READY="1") is False
    n.watchdog()
    assert n.failures == 2


def test_a_manager_that_does_not_read_costs_messages_not_a_stalled_loop(listener) -> None:
    """The kernel queues a few datagrams per unix socket (``net.unix.max_dgram_qlen``, 10 by
    default); past that a blocking send would wait forever. The notifier drops and counts."""
    import threading

    path, sock = listener
    n = Notifier(path, watchdog_usec="")
    sent = threading.Thread(target=lambda: [n.watchdog() for _ in range(5000)], daemon=True)
    sent.start()
    sent.join(timeout=10.0)
    assert not sent.is_alive(), "a send blocked on a full queue"
    assert 0 < n.failures < 5000  # some queued, the rest dropped
    assert sock.recv(4096) == b"WATCHDOG=1"


@pytest.mark.parametrize(("usec", "interval"), [("1000000", 0.5), ("200000", 0.1), ("0", math.inf),
                                                ("x", math.inf), ("-5", math.inf)])
def test_the_watchdog_interval_is_half_systemds_timeout(usec: str, interval: float) -> None:
    assert Notifier("", watchdog_usec=usec).watchdog_interval_s == interval


def test_a_value_of_two_lines_is_refused(listener) -> None:
    path, _ = listener
    with pytest.raises(ValueError, match="STATUS must be one line"):
        Notifier(path, watchdog_usec="").status("a\nb")


def test_the_watchdog_is_fed_while_cycles_keep_their_deadlines_and_starved_when_not(
        listener) -> None:
    path, sock = listener
    report = ServiceReport(Notifier(path, watchdog_usec="1000000"), period_s=0.02)
    t = 0.0
    report.on_cycle(t, "STANDBY")
    assert sock.recv(4096) == b"STATUS=STANDBY"
    for _ in range(30):  # 0.6 s of cycles every 20 ms: one ping (interval 0.5 s)
        t += 0.02
        report.on_cycle(t, "STANDBY")
    assert sock.recv(4096) == b"WATCHDOG=1"
    assert report.pings == 1
    report.on_cycle(t + 0.02, "ACTIVE")
    assert sock.recv(4096) == b"STATUS=ACTIVE"
    t += 0.02
    # the loop falls behind: a cycle every 100 ms, a fifth of its deadlines
    for _ in range(12):
        t += 0.1
        report.on_cycle(t, "ACTIVE")
    assert report.pings == 1 and report.withheld >= 2
    sock.settimeout(0.2)
    with pytest.raises(TimeoutError):
        sock.recv(4096)


def test_without_a_watchdog_only_the_mode_is_reported(listener) -> None:
    path, sock = listener
    report = ServiceReport(Notifier(path, watchdog_usec=""), period_s=0.02)
    for i in range(100):
        report.on_cycle(i * 0.02, "STANDBY")
    assert sock.recv(4096) == b"STATUS=STANDBY"
    assert report.pings == 0


def test_the_node_tells_systemd_ready_watchdog_and_stopping(listener, tmp_path) -> None:
    """``controller run`` as systemd starts it (NOTIFY_SOCKET, WATCHDOG_USEC): READY=1 with its
    mode once the bus is open, WATCHDOG=1 from the loop, STOPPING=1 on the way out, exit 0."""
    import os
    import subprocess
    import sys
    import threading

    path, sock = listener
    csv = tmp_path / "path.csv"
    csv.write_text("x_m,y_m\n" + "".join(f"{x},0.0\n" for x in range(0, 200, 2)))
    env = {**os.environ, "NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000",
           "OPENBLAS_NUM_THREADS": "1"}
    messages: list[str] = []
    done = threading.Event()

    def listen() -> None:  # as systemd does: read while the service runs
        sock.settimeout(0.1)
        while not done.is_set():
            with contextlib.suppress(TimeoutError):
                messages.append(sock.recv(4096).decode())

    listening = threading.Thread(target=listen, daemon=True)
    listening.start()
    try:
        proc = subprocess.run([sys.executable, "-m", "controller", "run", "--bus", "virtual",
                               "--path", str(csv), "--duration", "1.0"], env=env,
                              capture_output=True, text=True, timeout=60)
    finally:
        done.set()
        listening.join()
    assert proc.returncode == 0, proc.stderr
    assert messages[0] == "READY=1\nSTATUS=OFF"  # no engage request yet
    assert messages.count("WATCHDOG=1") >= 5  # 1 s at one ping per 0.1 s, less start-up
    assert messages[-1] == "STOPPING=1"
