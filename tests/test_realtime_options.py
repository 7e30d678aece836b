"""The node's real-time options (controller.node.realtime_options): CPU lists and FIFO priorities
checked before anything is opened; an option the system refuses is reported, not raised."""

from __future__ import annotations

import os

import pytest

from controller.node import realtime_options as rt


@pytest.mark.parametrize(("text", "cpus"), [("0", {0}), ("0,1", {0, 1}), ("0-1", {0, 1}),
                                            (" 1 , 0 ", {0, 1})])
def test_cpu_lists(text: str, cpus: set[int], monkeypatch) -> None:
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert rt.parse_cpus(text) == cpus


@pytest.mark.parametrize("text", ["2", "-1", "1-0", "a", "", "0-"])
def test_a_cpu_this_computer_has_not_is_refused(text: str, monkeypatch) -> None:
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    with pytest.raises(ValueError, match=repr(text)):
        rt.parse_cpus(text)


@pytest.mark.parametrize(("priority", "ok"), [(1, True), (99, True), (0, False), (100, False),
                                              (True, False), (50.0, False)])
def test_fifo_priorities(priority: object, ok: bool) -> None:
    if ok:
        assert rt.check_fifo_priority(priority) == priority
    else:
        with pytest.raises(ValueError, match="1-99"):
            rt.check_fifo_priority(priority)


def test_a_refused_option_is_reported_with_its_reason(monkeypatch) -> None:
    def denied(*_args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", denied)
    monkeypatch.setattr(os, "sched_setaffinity", denied)
    monkeypatch.setattr(rt, "_mlockall", lambda flags: "Cannot allocate memory")
    report = rt.apply_realtime(50, frozenset({0}), lock_memory=True)
    assert report.applied == ()
    assert report.refused == ("--cpu-affinity: Operation not permitted",
                              "--sched-fifo 50: Operation not permitted",
                              "--lock-memory: Cannot allocate memory")


def test_nothing_asked_nothing_done() -> None:
    assert rt.apply_realtime() == rt.RealtimeReport((), ())
