"""The node's real-time options: FIFO scheduling, CPU affinity and locked memory (Linux).

``--sched-fifo PRIO`` runs the process under SCHED_FIFO at PRIO (1-99): the loop then preempts
every normal task on its CPU. ``--cpu-affinity CPUS`` pins it to those CPUs (``3``, ``2,3``,
``0-3``), so that it keeps its caches and a CPU can be kept free for it. ``--lock-memory``
locks every page it has and will have into RAM (``mlockall(MCL_CURRENT | MCL_FUTURE)``), so
that no cycle waits for a page fault. The systemd unit sets the same through
``CPUSchedulingPolicy=``, ``CPUAffinity=`` and ``LimitMEMLOCK=``; the options are for a node
started by hand, and for one whose unit cannot.

Each needs a privilege (root, or CAP_SYS_NICE and a memlock limit): one that is refused is
reported with the reason and the node runs without it, as it does without the PM QoS request
(:mod:`controller.node.cpu_latency`).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from dataclasses import dataclass

#: mlockall(2)'s flags
MCL_CURRENT, MCL_FUTURE = 1, 2


def parse_cpus(text: str) -> frozenset[int]:
    """``3``, ``2,3`` or ``0-3`` as a set of CPU numbers; ValueError unless each is a CPU of
    this computer."""
    count = os.cpu_count() or 1
    cpus: set[int] = set()
    for part in text.split(","):
        low, dash, high = part.strip().partition("-")
        try:
            first, last = int(low), int(high if dash else low)
        except ValueError:
            raise ValueError(f"{text!r}: want CPU numbers like 3, 2,3 or 0-3") from None
        if not 0 <= first <= last < count:
            raise ValueError(f"{text!r}: this computer has CPUs 0-{count - 1}")
        cpus.update(range(first, last + 1))
    return frozenset(cpus)


def check_fifo_priority(priority: object) -> int:
    """``priority`` if SCHED_FIFO takes it (1-99 on Linux), else ValueError."""
    low = os.sched_get_priority_min(os.SCHED_FIFO)
    high = os.sched_get_priority_max(os.SCHED_FIFO)
    if isinstance(priority, bool) or not isinstance(priority, int) or \
            not low <= priority <= high:
        raise ValueError(f"want an integer priority {low}-{high}, got {priority!r}")
    return priority


@dataclass(frozen=True)
class RealtimeReport:
    """What was applied (for the start-up log) and what was refused, with why."""

    applied: tuple[str, ...]
    refused: tuple[str, ...]


def apply_realtime(sched_fifo: int | None = None, cpus: frozenset[int] | None = None,
                   lock_memory: bool = False) -> RealtimeReport:
    """Apply the options asked for to this process; never raises for want of a privilege."""
    applied: list[str] = []
    refused: list[str] = []
    if cpus is not None:
        try:
            os.sched_setaffinity(0, cpus)
            applied.append(f"CPUs {','.join(str(c) for c in sorted(cpus))}")
        except OSError as exc:
            refused.append(f"--cpu-affinity: {exc.strerror or exc}")
    if sched_fifo is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(sched_fifo))
            applied.append(f"SCHED_FIFO priority {sched_fifo}")
        except OSError as exc:
            refused.append(f"--sched-fifo {sched_fifo}: {exc.strerror or exc}")
    if lock_memory:
        error = _mlockall(MCL_CURRENT | MCL_FUTURE)
        if error is None:
            applied.append("memory locked")
        else:
            refused.append(f"--lock-memory: {error}")
    return RealtimeReport(tuple(applied), tuple(refused))


def _mlockall(flags: int) -> str | None:
    """mlockall(2) through the C library: None on success, else the reason."""
    name = ctypes.util.find_library("c")
    if name is None:
        return "no C library found"
    libc = ctypes.CDLL(name, use_errno=True)
    if libc.mlockall(flags) != 0:
        return os.strerror(ctypes.get_errno())
    return None
