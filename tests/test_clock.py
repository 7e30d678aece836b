"""The real-time loop, on a simulated clock: deadlines, spacing, missed deadlines, floods."""

from __future__ import annotations

import gc
import itertools

import can
import pytest

from controller.node.clock import collect_as_due, run_loop

PERIOD = 0.02
COMMAND_ID = 0x80
STATUS_ID = 0x200


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += max(0.0, seconds)


class FakeBus:
    """Frames arrive at scheduled times; recv advances the simulated clock."""

    def __init__(self, clock: FakeClock, arrivals: list[float], flood: bool = False) -> None:
        self.clock = clock
        self.arrivals = sorted(arrivals)
        self.flood = flood
        self.sent: list[float] = []  # hand-over times of the commands
        self.order: list[int] = []  # arbitration ids of every frame sent, in order

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.flood:
            self.clock.now += 1e-6
            return can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False)
        limit = self.clock.now + (timeout or 0.0)
        if self.arrivals and self.arrivals[0] <= limit:
            self.clock.now = max(self.clock.now, self.arrivals.pop(0))
            return can.Message(arbitration_id=0x121, data=bytes(8), is_extended_id=False)
        self.clock.now = limit
        return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.order.append(msg.arbitration_id)
        if msg.arbitration_id == COMMAND_ID:
            self.sent.append(self.clock.now)


class FakeCore:
    """Its inputs are complete whenever a frame arrived since the last step."""

    def __init__(self, clock: FakeClock, step_cost_s: float = 0.0,
                 finish_cost_s: float = 0.0) -> None:
        self.clock = clock
        self.fresh = False
        self.step_cost_s = step_cost_s
        self.finish_cost_s = finish_cost_s
        self.finished: list[tuple[float, int]] = []
        self.frames = 0
        self.steps: list[float] = []
        self.sent_marks: list[float] = []

    def on_frame(self, msg: can.Message, now_s: float) -> None:
        self.frames += 1
        self.fresh = msg.arbitration_id == 0x121

    def ready(self) -> bool:
        return self.fresh

    def mark_sent(self, t_s: float) -> None:
        self.sent_marks.append(t_s)

    def step(self, now_s: float) -> list[can.Message]:
        self.steps.append(now_s)
        self.fresh = False
        self.clock.now += self.step_cost_s
        return [can.Message(arbitration_id=COMMAND_ID, data=bytes(8), is_extended_id=False)]

    def finish(self, now_s: float) -> list[can.Message]:
        self.finished.append((now_s, len(self.sent_marks)))
        self.clock.now += self.finish_cost_s
        return [can.Message(arbitration_id=STATUS_ID, data=bytes(8), is_extended_id=False)]


def _run(arrivals, duration_s=1.0, step_cost_s=0.0, flood=False, finish_cost_s=0.0, **kw):
    clock = FakeClock()
    bus = FakeBus(clock, arrivals, flood)
    core = FakeCore(clock, step_cost_s, finish_cost_s)
    stats = run_loop(bus, core, period_s=PERIOD, duration_s=duration_s, clock=clock,
                     sleep=clock.sleep, keep_samples=10_000, **kw)
    assert len(core.sent_marks) == len(core.steps) == len(bus.sent)  # told of every send
    # every cycle: the command, then (after mark_sent) what finish returned
    assert bus.order == [COMMAND_ID, STATUS_ID] * len(core.steps)
    assert [marks for _, marks in core.finished] == list(range(1, len(core.steps) + 1))
    return stats, bus.sent, core.steps


def test_the_latency_ends_at_the_command_not_at_the_frames_that_follow_it():
    arrivals = [k * PERIOD + 0.004 for k in range(1, 40)]
    stats, _sent, _starts = _run(arrivals, step_cost_s=0.0002, finish_cost_s=0.003)
    assert len(stats.latencies_s) > 30
    # the step's 0.2 ms, not the 3 ms of finish (the first cycle waits out the spacing)
    assert sorted(stats.latencies_s)[len(stats.latencies_s) // 2] == pytest.approx(0.0002)


@pytest.mark.parametrize("jitter", [-0.0001, 0.0, 0.0001, 0.003])
def test_one_command_per_period_and_never_two_back_to_back(jitter: float):
    # poses arrive just before or just after each deadline: the case that once sent two
    # commands 0.1 ms apart
    arrivals = [k * PERIOD + jitter for k in range(1, 50)]
    stats, sent, _starts = _run(arrivals)
    gaps = [b - a for a, b in itertools.pairwise(sent)]
    assert min(gaps) >= 0.5 * PERIOD - 1e-9
    assert stats.missed_deadlines == 0
    # no more commands than periods, and not fewer than one per period
    assert abs(len(sent) - round(1.0 / PERIOD)) <= 1


def test_a_cycle_runs_as_soon_as_its_inputs_are_complete():
    arrivals = [k * PERIOD - 0.015 for k in range(1, 50)]  # 5 ms into each period
    stats, sent, _starts = _run(arrivals)
    assert stats.latencies_s and max(stats.latencies_s) < 1e-9
    assert all(abs((t % PERIOD) - 0.005) < 1e-6 for t in sent[1:40])


def test_one_early_pose_does_not_lock_the_loop_a_period_behind_its_inputs():
    # poses 0.2 ms before each deadline, and once an extra one just after a deadline: the
    # extra waits out the spacing, and every pose after it still gets its cycle at once
    # (a one-cycle-per-period rule made each of them wait 0.2 ms for its deadline, for good)
    arrivals = sorted([k * PERIOD - 0.0002 for k in range(1, 30)] + [5 * PERIOD + 0.0001])
    stats, _sent, _starts = _run(arrivals, duration_s=0.6)
    assert len(stats.latencies_s) == len(arrivals)
    extra = arrivals.index(5 * PERIOD + 0.0001)
    assert stats.latencies_s[extra] == pytest.approx(0.5 * PERIOD - 0.0003)
    assert max(stats.latencies_s[extra + 1:]) < 1e-12


def test_the_latency_starts_at_the_frame_that_completed_the_inputs_not_a_later_one():
    # a cycle at 19 ms; inputs complete at 21 ms, and the spacing holds their cycle back to
    # 29 ms; the frames at 23 and 25 ms do not restart the latency
    stats, sent, _starts = _run([0.019, 0.021, 0.023, 0.025], duration_s=0.05)
    assert sent[:2] == pytest.approx([0.019, 0.029])
    assert stats.latencies_s[:2] == pytest.approx([0.0, 0.008])


def test_without_inputs_the_cycle_still_runs_at_every_deadline():
    stats, sent, _starts = _run([])
    assert len(sent) == round(1.0 / PERIOD) - 1 or len(sent) == round(1.0 / PERIOD)
    assert all(abs(t - (k + 1) * PERIOD) < 1e-9 for k, t in enumerate(sent))
    assert stats.missed_deadlines == 0


def test_deadlines_count_from_a_given_start_ahead_of_now():
    clock = FakeClock()
    bus = FakeBus(clock, [])
    core = FakeCore(clock)
    stats = run_loop(bus, core, period_s=PERIOD, duration_s=0.1, clock=clock,
                     sleep=clock.sleep, start_s=0.005)
    # (the run ends at 0.105 s, before the deadline there)
    assert core.steps == pytest.approx([0.005 + k * PERIOD for k in range(1, 5)])
    assert stats.missed_deadlines == 0


def test_a_late_cycle_counts_and_skips_the_deadlines_it_missed():
    stats, _sent, starts = _run([], duration_s=0.5, step_cost_s=2.5 * PERIOD)
    assert stats.missed_deadlines >= 2
    # cycles start on the absolute grid t0 + k T: no drift after the late cycles
    assert len(starts) >= 5
    assert all(abs(t / PERIOD - round(t / PERIOD)) < 1e-6 for t in starts)
    # each late arrival is kept with the deadline it was late for, and they add up to the count
    assert stats.late_s
    assert all(reached - deadline >= PERIOD for deadline, reached in stats.late_s)
    assert sum(int((reached - deadline) // PERIOD)
               for deadline, reached in stats.late_s) == stats.missed_deadlines


def test_a_flood_of_frames_cannot_delay_the_cycle_by_more_than_one_period():
    stats, sent, _starts = _run([], duration_s=0.3, flood=True, max_frames_per_cycle=50)
    assert stats.deferred_frames > 0
    assert len(sent) >= round(0.3 / PERIOD) - 1
    gaps = [b - a for a, b in itertools.pairwise(sent)]
    assert max(gaps) <= 2 * PERIOD + 1e-9


class _Garbage:
    """A reference cycle: only the collector frees it. ``alive`` counts those not yet freed."""

    alive = 0

    def __init__(self) -> None:
        self.me = self
        _Garbage.alive += 1

    def __del__(self) -> None:
        _Garbage.alive -= 1


def test_the_collector_runs_between_cycles_not_inside_them():
    """Inside a cycle (step) automatic collection is off; after each cycle the loop collects
    what had become due, so cyclic garbage does not pile up; afterwards it is on again."""
    clock = FakeClock()
    bus = FakeBus(clock, [k * PERIOD + 0.004 for k in range(1, 40)])
    core = FakeCore(clock)
    enabled_in_step: list[bool] = []
    step = core.step

    def step_making_garbage(now_s: float) -> list[can.Message]:
        enabled_in_step.append(gc.isenabled())
        for _ in range(2000):  # more than a young generation's threshold per cycle
            _Garbage()
        return step(now_s)

    core.step = step_making_garbage  # type: ignore[method-assign]
    gc.collect()
    before = _Garbage.alive
    run_loop(bus, core, period_s=PERIOD, duration_s=0.8, clock=clock, sleep=clock.sleep)
    left = _Garbage.alive - before  # read at once: nothing allocated since the loop ended
    assert gc.isenabled()
    assert len(enabled_in_step) > 30 and not any(enabled_in_step)
    # 2000 objects of garbage a cycle, and no more than the last cycle's is left
    assert left <= 2000


def test_collect_as_due_follows_the_thresholds():
    gc.collect()
    threshold = gc.get_threshold()[0]
    gc.disable()
    try:
        assert collect_as_due() == -1  # nothing allocated since the collection
        junk = [_Garbage() for _ in range(threshold + 10)]
        del junk
        assert collect_as_due() >= 0
        assert gc.get_count()[0] < threshold
    finally:
        gc.enable()


def test_a_caller_who_turned_the_collector_off_gets_no_collections():
    clock = FakeClock()
    bus = FakeBus(clock, [k * PERIOD + 0.004 for k in range(1, 20)])
    core = FakeCore(clock)
    step = core.step

    def step_making_garbage(now_s: float) -> list[can.Message]:
        for _ in range(2000):
            _Garbage()
        return step(now_s)

    core.step = step_making_garbage  # type: ignore[method-assign]
    gc.collect()
    gc.disable()
    try:
        before = _Garbage.alive
        run_loop(bus, core, period_s=PERIOD, duration_s=0.3, clock=clock, sleep=clock.sleep)
        left = _Garbage.alive - before
        assert not gc.isenabled()
        assert left >= 10 * 2000  # nothing collected them
    finally:
        gc.enable()
        gc.collect()


def test_the_real_time_loop_runs_on_the_monotonic_clock():
    """The node's timers take differences of this clock: a wall clock steps (NTP, the user)."""
    import inspect
    import time

    assert inspect.signature(run_loop).parameters["clock"].default is time.monotonic
