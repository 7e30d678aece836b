"""A Linux PM QoS request that keeps the CPUs out of deep idle states while the loop runs.

Why: a loop that sleeps 19 ms of every 20 lets its CPU go idle, and waking it costs. Measured on
this project's CI machine (a Firecracker VM whose idle driver halts the virtual CPU), one cycle
of the node took about 1.5 to 2 times as long after a 19 ms sleep as back to back. Writing a
maximum wake-up latency to ``/dev/cpu_dma_latency`` and keeping the file open is the kernel's
interface for asking the idle governor to stay in shallow states (0 us: polling only); the
request ends when the file is closed. It is what ``cyclictest`` does by default and what the
``latency-performance`` profile of ``tuned`` sets, and it costs power: with 0 us the idle CPUs
spin. Opening the file needs root (or a udev rule granting it); without it the loop runs as
before and the caller is told why.
"""

from __future__ import annotations

import contextlib
import os
import struct
from collections.abc import Iterator

#: the PM QoS file of the CPU wake-up latency (Documentation/power/pm_qos_interface.rst)
CPU_DMA_LATENCY = "/dev/cpu_dma_latency"


def check_cpu_latency_us(max_us: object) -> int:
    """``max_us`` if it is a latency the kernel takes (an int32 of microseconds >= 0), else
    ValueError; callers check it before they open a bus."""
    if isinstance(max_us, bool) or not isinstance(max_us, int) or not 0 <= max_us < 2**31:
        raise ValueError(f"cpu latency must be an integer number of microseconds, "
                         f"0 <= US < 2**31, got {max_us!r}")
    return max_us


@contextlib.contextmanager
def hold_cpu_latency(max_us: int, device: str = CPU_DMA_LATENCY) -> Iterator[str | None]:
    """Hold a request for at most ``max_us`` [us] of CPU wake-up latency inside the block.

    Yields None when the request is held, else the reason it is not (no such file, no
    permission); the block runs either way. Raises ValueError for a latency that
    :func:`check_cpu_latency_us` refuses.
    """
    check_cpu_latency_us(max_us)
    refused: str | None = None
    fd = -1
    try:
        fd = os.open(device, os.O_WRONLY)
        # the kernel takes a native 32-bit integer (or its hex text)
        os.write(fd, struct.pack("=i", max_us))
    except OSError as exc:
        refused = f"{device}: {exc.strerror or exc}"
        if fd >= 0:
            os.close(fd)
            fd = -1
    # outside the except: an error of the block must not carry this one as its context
    try:
        yield refused
    finally:
        if fd >= 0:
            os.close(fd)
