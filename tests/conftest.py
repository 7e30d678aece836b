"""Shared fixtures: a private network namespace for tests that cross processes, and the
kernel's vcan0 for the SocketCAN tests (``-m socketcan``; ``make test-vcan`` runs them in a
virtual machine whose kernel has it)."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import uuid
from dataclasses import dataclass
from pathlib import Path

import pytest


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@dataclass(frozen=True)
class NetNs:
    """A network namespace with only ``lo``, up, and 224.0.0.0/4 routed to it.

    Multicast sent inside cannot leave the machine: the namespace has no other interface.
    """

    name: str

    def popen(self, args: list[str], **kwargs) -> subprocess.Popen:
        # SIGINT at its default in the child: a suite started in the background (SIGINT
        # ignored, as a shell leaves it for its background jobs) would pass the ignoring on, and a
        # program that relies on Python's own KeyboardInterrupt (can.logger) would never stop
        kwargs.setdefault("preexec_fn", _default_sigint)
        return subprocess.Popen(["ip", "netns", "exec", self.name, *args], **kwargs)

    def python(self, code: str, *args: str, **kwargs) -> subprocess.Popen:
        return self.popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True, **kwargs)


@pytest.fixture
def netns():
    if os.geteuid() != 0:
        pytest.skip("creating a network namespace needs root (CI runs as root)")
    if shutil.which("ip") is None:
        pytest.skip("the `ip` command (iproute2) is missing")
    name = f"tubesteer-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    made = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f"cannot create a network namespace: {made.stderr.strip()}")
    try:
        for cmd in (["link", "set", "lo", "up"], ["route", "add", "224.0.0.0/4", "dev", "lo"]):
            subprocess.run(["ip", "-n", name, *cmd], check=True, capture_output=True)
        yield NetNs(name)
    finally:
        subprocess.run(["ip", "netns", "del", name], capture_output=True)


def vcan_missing(channel: str = "vcan0") -> str | None:
    """Why this kernel cannot give a SocketCAN test ``channel``, or None if it can."""
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (AttributeError, OSError) as exc:
        return f"this kernel has no SocketCAN ({exc})"
    if not Path(f"/sys/class/net/{channel}").exists():
        return (f"no {channel} interface (modprobe vcan; ip link add dev {channel} type vcan; "
                f"ip link set up {channel})")
    return None


def _socketcan_unavailable(reason: str) -> None:
    """Skip a SocketCAN test for ``reason`` (the kernel or a tool lacks what it needs), or fail
    it with TUBESTEER_REQUIRE_VCAN=1 (``make test-vcan``: a skip there would hide a test not
    run). The guide asks for this skip: SocketCAN is the real target, and CI's kernel has none."""
    if os.environ.get("TUBESTEER_REQUIRE_VCAN") == "1":
        pytest.fail(f"TUBESTEER_REQUIRE_VCAN=1 but {reason}")
    pytest.skip(reason)


@pytest.fixture
def vcan0() -> str:
    """The channel ``vcan0`` (see :func:`_socketcan_unavailable` where there is none)."""
    reason = vcan_missing("vcan0")
    if reason is not None:
        _socketcan_unavailable(reason)
    return "vcan0"


@pytest.fixture
def candump() -> str:
    """can-utils' candump (see :func:`_socketcan_unavailable` where it is missing)."""
    path = shutil.which("candump")
    if path is None:
        _socketcan_unavailable("candump (can-utils) is missing")
    assert path is not None
    return path


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """TUBESTEER_TIMEOUT_SCALE (make test-vcan sets it: Python runs 10-30x slower under
    emulation) multiplies every test's own timeout marker, which pytest-timeout takes over the
    command line's."""
    text = os.environ.get("TUBESTEER_TIMEOUT_SCALE", "")
    if not text:
        return
    try:
        scale = float(text)
    except ValueError:
        raise pytest.UsageError(f"TUBESTEER_TIMEOUT_SCALE={text!r}: want a number") from None
    if not scale >= 1.0:
        raise pytest.UsageError(f"TUBESTEER_TIMEOUT_SCALE={text!r}: want a number >= 1")
    for item in items:
        marker = item.get_closest_marker("timeout")
        seconds = None if marker is None else (marker.args[0] if marker.args
                                               else marker.kwargs.get("timeout"))
        if isinstance(seconds, int | float):
            item.add_marker(pytest.mark.timeout(seconds * scale), append=False)
