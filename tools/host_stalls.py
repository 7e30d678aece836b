"""The host's own stalls: a process that does nothing but wake at the loop's deadlines.

Why: the loop bench counts the node's missed deadlines, but a missed deadline can be the node's
(a cycle too slow) or the machine's (nothing in the process ran). A watcher that only sleeps
to absolute deadlines ``start + k * period`` on the monotonic clock, and counts the deadlines
it missed by the rule of :mod:`controller.node.clock`, tells the two apart: what it misses no
program on that CPU can meet. It is ``cyclictest`` (rt-tests) in spirit, with the loop's period and
counting instead of a real-time priority, and it is also a check of an in-car computer before
the node is deployed on it.

The loop bench runs one watcher per CPU, pinned to it (a stalled virtual CPU stops only what
runs on it), three quarters of a period after the car's frames begin, so that its wake-ups
fall neither inside the node's cycles nor at its deadlines. Times are ``time.monotonic()``
[s], the same clock in every process of the machine, so the watchers' stalls and the node's
missed deadlines compare.

    python -m tools.host_stalls [--period-s T] [--duration-s D] [--cpu N]
                                     [--start-s T0] [--stall-ms MS] [--json FILE|-]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass

#: a wake-up later than this [s] is recorded as a stall; here the watcher's p99 lateness is
#: about 0.3 ms, so 5 ms is well clear of its ordinary jitter
STALL_S = 0.005

#: at most this many stalls are kept (they are counted all the same)
MAX_STALLS = 10_000


@dataclass(frozen=True)
class Stall:
    """A wake-up later than the stall threshold: due at ``due_s``, ran at ``woke_s`` [s,
    ``time.monotonic``], on CPU ``cpu`` (None: not pinned)."""

    due_s: float
    woke_s: float
    cpu: int | None


@dataclass(frozen=True)
class WatchResult:
    """What one watcher saw. ``wakeups`` + ``missed_deadlines`` = ``deadlines``, the number of
    deadlines from its start to the end of its run (fewer than the run's if it started late);
    lateness [s] is a wake-up's time past its deadline."""

    cpu: int | None
    period_s: float
    deadlines: int
    wakeups: int
    missed_deadlines: int
    late_p50_s: float
    late_p99_s: float
    late_max_s: float
    stalls_total: int
    stalls: tuple[Stall, ...]

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> WatchResult:
        fields = dict(d)
        fields["stalls"] = tuple(Stall(**s) for s in d["stalls"])
        return cls(**fields)


def check_watch(period_s: float, duration_s: float, stall_s: float) -> None:
    """ValueError unless the period, duration and stall threshold are finite and positive."""
    for name, value in (("period", period_s), ("duration", duration_s), ("stall", stall_s)):
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"{name} must be a finite number of seconds > 0, got {value!r}")


def watch(period_s: float, duration_s: float, *, start_s: float | None = None,
          stall_s: float = STALL_S, cpu: int | None = None,
          clock: Callable[[], float] = time.monotonic,
          sleep: Callable[[float], None] = time.sleep) -> WatchResult:
    """Sleep to each deadline ``start_s + k * period_s`` (k >= 1; ``start_s`` defaults to now)
    until ``start_s + duration_s`` and measure how late each wake-up is; a start already past
    begins at the next deadline.

    A wake-up later than a whole period has missed the deadlines in between; they are counted
    and skipped, as the loop skips them. ``cpu`` only labels the result (pin the process
    first).
    """
    check_watch(period_s, duration_s, stall_s)
    t0 = clock() if start_s is None else start_s
    # the last deadline's index, counted once: t0 + k * T <= t0 + D drops it to rounding
    last = math.floor(duration_s / period_s + 1e-9)
    lateness: list[float] = []
    stalls: list[Stall] = []
    stalls_total = 0
    missed = 0
    # deadlines that passed before the watcher started are not its misses
    k = first = max(1, math.floor((clock() - t0) / period_s) + 1)
    while k <= last:
        due = t0 + k * period_s
        wait = due - clock()
        if wait > 0.0:
            sleep(wait)
        woke = clock()
        late = max(0.0, woke - due)
        lateness.append(late)
        if late > stall_s:
            stalls_total += 1
            if len(stalls) < MAX_STALLS:
                stalls.append(Stall(due_s=due, woke_s=woke, cpu=cpu))
        # the deadlines after the run's end are not its misses
        skipped = min(int(late // period_s), last - k)
        missed += skipped
        k += 1 + skipped
    lateness.sort()
    n = len(lateness)
    return WatchResult(
        cpu=cpu, period_s=period_s, deadlines=max(0, last - first + 1), wakeups=n,
        missed_deadlines=missed,
        late_p50_s=lateness[n // 2] if n else 0.0,
        late_p99_s=lateness[min(n - 1, int(0.99 * n))] if n else 0.0,
        late_max_s=lateness[-1] if n else 0.0, stalls_total=stalls_total,
        stalls=tuple(stalls))


def overlapping(intervals: Iterable[tuple[float, float]], stalls: Sequence[Stall]) -> int:
    """How many of ``intervals`` (start, end) [s] overlap at least one stall's (due, woke)."""
    return sum(1 for a, b in intervals
               if any(s.due_s < b and s.woke_s > a for s in stalls))


def spawn(period_s: float, duration_s: float, start_s: float, cpus: Iterable[int],
          stall_s: float = STALL_S) -> list[subprocess.Popen]:
    """Start one watcher process per CPU in ``cpus``, pinned to it; read them with
    :func:`collect`."""
    check_watch(period_s, duration_s, stall_s)
    procs: list[subprocess.Popen] = []
    try:
        for cpu in cpus:
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "tools.host_stalls", "--period-s", repr(period_s),
                 "--duration-s", repr(duration_s), "--start-s", repr(start_s), "--cpu",
                 str(cpu), "--stall-ms", repr(stall_s * 1e3), "--json", "-"],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    except OSError:
        stop(procs)
        raise
    return procs


def stop(procs: Iterable[subprocess.Popen]) -> None:
    """Kill the watchers still running and reap them (pipes closed)."""
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


def collect(procs: Iterable[subprocess.Popen], timeout_s: float) -> list[WatchResult]:
    """Wait for the watchers of :func:`spawn` and read their results; RuntimeError names a
    watcher that failed."""
    results = []
    for proc in procs:
        out, err = proc.communicate(timeout=timeout_s)
        if proc.returncode != 0:
            raise RuntimeError(f"host stall watcher {' '.join(map(str, proc.args[1:]))} "
                               f"failed ({proc.returncode}): {err.strip()}")
        results.append(WatchResult.from_dict(json.loads(out)))
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.host_stalls",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--period-s", type=float, default=0.02, help="deadline period [s]")
    parser.add_argument("--duration-s", type=float, default=60.0, help="how long to watch [s]")
    parser.add_argument("--start-s", type=float, default=None,
                        help="time.monotonic() of deadline 0 (default: now)")
    parser.add_argument("--cpu", type=int, default=None, help="pin the watcher to this CPU")
    parser.add_argument("--stall-ms", type=float, default=STALL_S * 1e3,
                        help="a wake-up later than this [ms] is recorded as a stall")
    parser.add_argument("--json", default="-", help="where to write the result (- : stdout)")
    args = parser.parse_args(argv)
    try:
        check_watch(args.period_s, args.duration_s, args.stall_ms * 1e-3)
        if args.start_s is not None and not math.isfinite(args.start_s):
            raise ValueError(f"--start-s must be finite, got {args.start_s!r}")
        if args.cpu is not None:
            if args.cpu not in os.sched_getaffinity(0):
                raise ValueError(f"--cpu {args.cpu}: not one of this process's CPUs "
                                 f"{sorted(os.sched_getaffinity(0))}")
            os.sched_setaffinity(0, {args.cpu})
    except ValueError as exc:
        parser.error(str(exc))
    result = watch(args.period_s, args.duration_s, start_s=args.start_s,
                   stall_s=args.stall_ms * 1e-3, cpu=args.cpu)
    text = json.dumps(result.as_dict()) + "\n"
    if args.json == "-":
        sys.stdout.write(text)
    else:
        with open(args.json, "w") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
