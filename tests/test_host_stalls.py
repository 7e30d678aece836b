"""The host stall watcher (tools/host_stalls.py): its counting on a scripted clock, its
matching of the node's late deadlines, and the watcher process as the loop bench starts it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

from tools.host_stalls import (
    Stall,
    WatchResult,
    collect,
    main,
    overlapping,
    spawn,
    watch,
)

PERIOD = 0.0125  # exact in binary: deadlines are exact multiples


class ScriptedClock:
    """Sleeps land exactly on time, except the wake-ups given in ``late`` (deadline index ->
    seconds late)."""

    def __init__(self, late: dict[int, float]) -> None:
        self.now = 0.0
        self.late = late

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds
        k = round(self.now / PERIOD)
        self.now += self.late.pop(k, 0.0)


def test_an_on_time_host_misses_nothing_and_wakes_at_every_deadline():
    clock = ScriptedClock({})
    r = watch(PERIOD, 20 * PERIOD, clock=clock, sleep=clock.sleep)
    assert (r.wakeups, r.missed_deadlines, r.stalls_total, r.late_max_s) == (20, 0, 0, 0.0)


def test_a_stall_counts_the_deadlines_it_covered_by_the_loops_rule_and_is_recorded():
    # deadline 5 is reached 2.5 periods late: deadlines 6 and 7 are missed and skipped, as the
    # loop skips them; a 1 ms lateness at deadline 12 is jitter, not a stall
    clock = ScriptedClock({5: 2.5 * PERIOD, 12: 0.001})
    r = watch(PERIOD, 20 * PERIOD, clock=clock, sleep=clock.sleep, cpu=1)
    assert r.missed_deadlines == 2
    assert r.wakeups + r.missed_deadlines == r.deadlines == 20
    assert r.stalls_total == 1
    (stall,) = r.stalls
    assert stall == Stall(due_s=pytest.approx(5 * PERIOD), woke_s=pytest.approx(7.5 * PERIOD),
                          cpu=1)
    assert r.late_max_s == pytest.approx(2.5 * PERIOD)
    assert WatchResult.from_dict(json.loads(json.dumps(r.as_dict()))) == r


def test_deadlines_before_the_watcher_started_are_not_its_misses():
    clock = ScriptedClock({})
    clock.now = 3.2 * PERIOD
    r = watch(PERIOD, 10 * PERIOD, start_s=0.0, clock=clock, sleep=clock.sleep)
    assert (r.missed_deadlines, r.wakeups, r.deadlines) == (0, 7, 7)  # deadlines 4 to 10


def test_a_stall_at_the_end_counts_no_deadline_after_the_run():
    clock = ScriptedClock({20: 1.5 * PERIOD})
    r = watch(PERIOD, 20 * PERIOD, clock=clock, sleep=clock.sleep)
    assert (r.wakeups, r.missed_deadlines, r.stalls_total) == (20, 0, 1)


def test_the_last_deadline_is_kept_when_the_duration_is_not_exact_in_binary():
    clock = ScriptedClock({})
    r = watch(0.1, 0.3, clock=clock, sleep=clock.sleep)
    assert (r.deadlines, r.wakeups) == (3, 3)


@pytest.mark.parametrize("bad", [0.0, -0.02, float("nan"), float("inf")])
def test_a_bad_period_or_duration_is_refused(bad: float):
    with pytest.raises(ValueError, match="period"):
        watch(bad, 1.0)
    with pytest.raises(ValueError, match="duration"):
        watch(0.02, bad)


def test_a_late_deadline_of_the_node_matches_only_a_stall_it_overlaps():
    stalls = [Stall(due_s=10.0, woke_s=10.05, cpu=0), Stall(due_s=20.0, woke_s=20.2, cpu=1)]
    late = [(10.02, 10.07), (19.9, 19.99), (20.1, 20.3), (30.0, 30.1)]
    assert overlapping(late, stalls) == 2
    assert overlapping([], stalls) == 0
    assert overlapping(late, []) == 0


def test_the_watcher_process_reports_every_deadline_of_its_run():
    cpu = min(os.sched_getaffinity(0))
    # 2 s to start: a loaded machine can take a while to start an interpreter
    procs = spawn(PERIOD, 20 * PERIOD, start_s=time.monotonic() + 2.0, cpus=[cpu])
    (r,) = collect(procs, timeout_s=30)
    assert r.cpu == cpu and r.period_s == PERIOD
    # whatever the host did, every deadline was either woken at or counted as missed
    assert r.deadlines == 20
    assert r.wakeups + r.missed_deadlines == 20
    assert 0.0 <= r.late_p50_s <= r.late_p99_s <= r.late_max_s


def test_a_failed_watcher_is_named_not_read():
    proc = subprocess.Popen([sys.executable, "-c", "import sys; sys.exit('no such cpu')"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    with pytest.raises(RuntimeError, match="no such cpu"):
        collect([proc], timeout_s=30)


@pytest.mark.parametrize("argv, message", [
    (["--period-s", "0"], "period"),
    (["--duration-s", "-1"], "duration"),
    (["--cpu", "4096"], "--cpu 4096"),
    (["--start-s", "nan"], "--start-s"),
])
def test_bad_arguments_are_refused_with_the_reason(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err

