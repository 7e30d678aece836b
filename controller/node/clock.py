"""The real-time receive loop: absolute 20 ms deadlines on the monotonic clock, no drift.

The loop is the imperative shell around a node core (anything with ``on_frame(msg, now_s)``,
``ready()``, ``step(now_s) -> list[can.Message]``, ``mark_sent(t_s)`` and ``finish(now_s) ->
list[can.Message]``). A cycle sends the frames of ``step`` (the command), stamps their hand-over
with ``mark_sent``, then sends those of ``finish`` (the status). It receives with its own loop,
not a Notifier thread, so that receiving and stepping never race:

* frames are received until the cycle's deadline; each is handed to the core at once;
* a cycle runs as soon as the core says its inputs for the cycle are complete (``ready()``, e.g.
  the pose pair arrived) or, if no cycle ran in the period, at its deadline; never sooner than
  ``min_spacing`` (half a period by default) after the previous cycle, so that a deadline cycle
  and a data-triggered one cannot send two commands back to back (the limiter's rate step
  scales with the time since the last command, so a closer one is also a smaller one). With
  inputs once a period, as the DBC's pose comes, that is one cycle per period; inputs that
  came faster than half a period would get two;
* deadlines are ``t0 + k * period``; a step that ends after the next deadline counts the deadlines
  it missed and skips them instead of running a burst of late cycles;
* at most ``max_frames_per_cycle`` frames are handled per period; the rest stay in the driver's
  bounded queue and are counted as deferred, so a flood can delay the loop by at most one cycle;
* everything allocated before the loop is moved out of the garbage collector's reach
  (:func:`gc.freeze`) while it runs: a full collection of the node's ~80,000 set-up objects
  takes about 23 ms here, longer than a period, and the loop's own garbage is small;
* the collector runs only between cycles, not wherever an allocation crosses its threshold
  (which would be inside a cycle as often as not): automatic collection is off in the loop,
  and after each cycle the loop runs the young collection the automatic policy would have run
  by then (:func:`collect_as_due`, with the interpreter's thresholds).
"""

from __future__ import annotations

import gc
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import can


class NodeCore(Protocol):
    def on_frame(self, msg: can.Message, now_s: float) -> None: ...
    def ready(self) -> bool: ...
    def step(self, now_s: float) -> list[can.Message]: ...
    def mark_sent(self, t_s: float) -> None: ...
    def finish(self, now_s: float) -> list[can.Message]: ...


@dataclass
class LoopStats:
    """What the loop measured; ``latencies_s`` has, for every cycle that took a complete set
    of inputs, the arrival of the frame that completed them -> the command (the frames of
    ``step``) handed to the bus, waits for the next period included; ``send_times_s`` are the
    hand-overs of every cycle;
    ``late_s`` holds, for each time the loop got to a deadline so late that it missed the next
    ones, that deadline and the time it got there [s, the loop's clock]."""

    cycles: int = 0
    missed_deadlines: int = 0
    deferred_frames: int = 0
    frames_in: int = 0
    send_errors: int = 0
    latencies_s: list[float] = field(default_factory=list)
    send_times_s: list[float] = field(default_factory=list)
    late_s: list[tuple[float, float]] = field(default_factory=list)


def run_loop(bus: can.BusABC, core: NodeCore, *, period_s: float = 0.02,
             stop: threading.Event | None = None, duration_s: float | None = None,
             max_frames_per_cycle: int = 200, keep_samples: int = 0,
             min_spacing: float = 0.5,
             clock: Callable[[], float] = time.monotonic,
             sleep: Callable[[float], None] = time.sleep,
             on_cycle: Callable[[float], None] | None = None,
             start_s: float | None = None) -> LoopStats:
    """Run ``core`` on ``bus`` until ``stop`` is set or ``duration_s`` has passed.

    Deadlines are ``start_s + k * period_s`` (k >= 1) on ``clock`` [s]; ``start_s`` defaults
    to now and may lie ahead (the loop then receives until its first deadline). The duration
    counts from ``start_s``.
    """
    # a caller (or an outer loop) that froze already keeps its own freeze
    freeze = gc.get_freeze_count() == 0
    if freeze:
        gc.collect()
        gc.freeze()
    automatic = gc.isenabled()
    gc.disable()
    try:
        # a caller who turned the collector off keeps it off: no collections in between either
        return _loop(bus, core, period_s, stop or threading.Event(), duration_s,
                     max_frames_per_cycle, keep_samples, min_spacing, clock, sleep, on_cycle,
                     automatic, start_s)
    finally:
        if automatic:
            gc.enable()
        if freeze:
            gc.unfreeze()


def collect_as_due() -> int:
    """Run the young collection that CPython's automatic policy has due now, if any: generation
    1 if its count exceeds its threshold, else generation 0 if its count does. Returns the
    generation collected, or -1 for none.

    The oldest generation is left out: a full collection walks every object kept since the
    loop began (a harness's records), which is why CPython itself runs one only once those
    have grown by a quarter, a count Python does not expose. What reaches that generation is
    what the loop keeps; its garbage is freed by reference counting or by the young
    collections.
    """
    counts, thresholds = gc.get_count(), gc.get_threshold()
    if thresholds[0] <= 0 or counts[0] <= thresholds[0]:
        return -1
    generation = 1 if counts[1] > thresholds[1] > 0 else 0
    gc.collect(generation)
    return generation


def _loop(bus: can.BusABC, core: NodeCore, period_s: float, stop: threading.Event,
          duration_s: float | None, max_frames_per_cycle: int, keep_samples: int,
          min_spacing: float, clock: Callable[[], float], sleep: Callable[[float], None],
          on_cycle: Callable[[float], None] | None, collect: bool,
          start_s: float | None) -> LoopStats:
    stats = LoopStats()
    t0 = clock() if start_s is None else start_s
    k = 1
    deadline = t0 + period_s
    handled = 0
    stepped = False
    completed_at: float | None = None
    last_step = -float("inf")
    end = None if duration_s is None else t0 + duration_s
    while not stop.is_set():
        now = clock()
        if end is not None and now >= end:
            break
        due = now >= deadline
        early_ok = now - last_step >= min_spacing * period_s - 1e-9  # 1e-9: float slack
        triggered = completed_at is not None or core.ready()
        # the deadline's cycle runs only if none ran in its period; one for new inputs runs
        # whenever the spacing allows, also in a period that had one: a rule of one cycle per
        # period let a cycle that ran just after a deadline make every later one wait for
        # its deadline (locked a period behind the inputs)
        fallback = due and not stepped
        go = fallback or (triggered and early_ok)
        new_period = False
        if go:
            # inputs that completed after the deadline make this cycle the new period's
            new_period = completed_at is not None and completed_at >= deadline
            _send_all(bus, core.step(now), stats)
            sent = clock()
            core.mark_sent(sent)
            # what may follow the command (status, bookkeeping) goes after it
            _send_all(bus, core.finish(now), stats)
            # spacing counts from the send: a slow cycle then a fast one cannot bunch up
            last_step = sent
            stats.cycles += 1
            if keep_samples and len(stats.send_times_s) < keep_samples:
                stats.send_times_s.append(sent)
                if completed_at is not None:
                    stats.latencies_s.append(sent - completed_at)
            # the step took the inputs; any that complete later are the next cycle's
            completed_at = None
            stepped = True
            if on_cycle is not None:
                on_cycle(now)
            if collect:
                # the idle part of the period: this cycle's garbage, not inside the next
                collect_as_due()
        if due:
            # next period; skip (and count) the deadlines that passed while we were late
            reached = clock()
            late = int((reached - deadline) // period_s)
            if late > 0:
                stats.missed_deadlines += late
                if keep_samples and len(stats.late_s) < keep_samples:
                    stats.late_s.append((deadline, reached))
            k += 1 + max(0, late)
            deadline = t0 + k * period_s
            stepped = go and new_period
            handled = 0
        if go or due:
            continue
        if handled >= max_frames_per_cycle:
            stats.deferred_frames += 1
            sleep(max(0.0, min(deadline - clock(), period_s)))
            continue
        wait = deadline - now
        if triggered:
            # inputs complete but too soon after the last cycle: wait out the spacing only
            wait = min(wait, last_step + min_spacing * period_s - now)
        msg = bus.recv(timeout=max(0.0, wait))
        if msg is None:
            continue
        handled += 1
        stats.frames_in += 1
        arrival = clock()
        core.on_frame(msg, arrival)
        # the first frame that completes the inputs starts their latency, also when they
        # wait out the spacing
        if completed_at is None and core.ready():
            completed_at = arrival
    return stats


def _send_all(bus: can.BusABC, frames: list[can.Message], stats: LoopStats) -> None:
    for frame in frames:
        try:
            bus.send(frame)
        except can.CanError:
            # a full transmit queue or a bus-off must not kill the loop; the next cycle retries
            stats.send_errors += 1
