"""The PM QoS request of the real-time loop (controller/node/cpu_latency.py), on a stand-in file."""

from __future__ import annotations

import struct

import pytest

from controller.node.cpu_latency import hold_cpu_latency


def test_the_request_is_written_as_a_32_bit_integer_and_held_inside_the_block(tmp_path):
    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    with hold_cpu_latency(25, device=str(device)) as refused:
        assert refused is None
        assert struct.unpack("=i", device.read_bytes()) == (25,)


def test_a_missing_or_forbidden_device_is_reported_and_the_block_still_runs(tmp_path):
    ran = False
    with hold_cpu_latency(0, device=str(tmp_path / "absent")) as refused:
        ran = True
    assert ran and refused is not None and "absent" in refused


@pytest.mark.parametrize("bad", [-1, 1.5, True, 2**31])
def test_a_bad_latency_is_refused(bad):
    with pytest.raises(ValueError, match="microseconds"), hold_cpu_latency(bad):
        pass
