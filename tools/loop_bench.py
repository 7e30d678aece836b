"""Benchmark of the node's real-time loop on the ``virtual`` bus (``make bench``; not a test).

A scripted car in a second thread sends, every period, the frames of one control cycle (the
10 ms frames twice) for a car driving exactly on a straight path, engaged, one frame time of a
500 kbit/s bus apart (``FRAME_TIME_S``: a real bus never delivers two frames closer; the node
does the work of each frame before the next is on the wire, as it would in the car). The node
runs in :func:`controller.node.clock.run_loop` in the main thread. Measured, over every cycle:

* latency: arrival of the frame that completes a cycle's inputs (PoseHeading) to the moment the
  command frame has been handed to the bus, for every cycle that took new inputs;
* heading pickup: from the car's send of that frame to the node taking it off the bus, which
  the latency does not include (thread wake-up, or the node still busy with the last frame);
* period jitter: the spacing of successive command frames minus the period;
* missed deadlines, as the loop counts them;
* beside the node, the host's own: one watcher process per CPU (:mod:`tools.host_stalls`)
  that only sleeps to the same period's deadlines, 3/4 of a period after the car's frames. Its
  missed deadlines are the machine's; each of the node's late deadlines is matched against the
  watchers' stalls (``host.node_late_in_host_stalls`` of ``host.node_late``).

* with ``--cpu-latency-us US``, the same while a PM QoS request for at most US microseconds
  of CPU wake-up latency is held (:mod:`controller.node.cpu_latency`; needs root).

    python -m tools.loop_bench [--cycles N] [--period-s T] [--solver S]
                                    [--cpu-latency-us US] [--frame-time-s S]
                                    [--no-host-watch] [--json FILE]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import subprocess
import threading
import time
import uuid
from collections import Counter
from dataclasses import replace
from pathlib import Path

import can
import numpy as np

from controller.law.mpc_config import PROFILES
from controller.law.path import ReferencePath
from controller.node.clock import run_loop
from controller.node.core import ControllerCore
from controller.node.cpu_latency import hold_cpu_latency
from controller.node.params import profile_defaults
from dbc.bus import open_bus
from dbc.codec import Sender, load_database
from tools import host_stalls

#: how far ahead of now a run's time line starts [s]: the watcher processes start meanwhile
#: (about 0.1 s here)
START_LEAD_S = 1.0

#: the bench car's speed [m/s]
SPEED_MPS = 20.0
#: the bus time of one 8-byte standard frame at 500 kbit/s (about 125 bits with stuffing): two
#: frames on a real bus never arrive closer than this
FRAME_TIME_S = 250e-6


def car_frames(tx: Sender, t_s: float, speed_mps: float, driver: bool) -> list[can.Message]:
    """The frames of one control cycle at time ``t_s`` [s] of a car driving exactly on the
    bench's straight path at ``speed_mps``, in bus order: the 10 ms frames twice, the driver
    request if ``driver``, then the pose's two halves (the heading completes the cycle)."""
    frames = []
    for _ in range(2):
        frames.append(tx.pack("VehicleDynamics", {"VehicleSpeed": speed_mps, "YawRate": 0.0,
                                                  "LatAccel": 0.0}))
        frames.append(tx.pack("SteeringStatus", {
            "ActuatorState": 2, "SteerAngleMeas": 0.0, "SteerRateMeas": 0.0,
            "ActuatorFault": 0, "CmdRejectCount": 0}))
    if driver:
        # the switch pressed 0.1 s in: a node engages only on a press it sees
        frames.append(tx.pack("DriverRequest", {"EngageRequest": int(t_s >= 0.1),
                                                "BrakePressed": 0, "DriverSteerTorque": 0.0}))
    frames.append(tx.pack("PosePosition", {"PoseX": speed_mps * t_s, "PoseY": 0.0}))
    frames.append(tx.pack("PoseHeading", {"PoseStatus": 2, "PoseHeading": 0.0,
                                          "PoseStdDevXY": 0.02, "PoseStdDevHeading": 0.002}))
    return frames


def bench_path(length_m: float = 2000.0) -> ReferencePath:
    """The bench's straight path along x from -10 m, ``length_m`` [m] long and then the road
    the plan looks ahead on, points every 0.5 m: the car drives it once, never jumping back
    (a pose that jumps is a fault the node reacts to)."""
    end = length_m + 100.0
    x = np.linspace(-10.0, end, round((end + 10.0) / 0.5) + 1)
    return ReferencePath.from_points(x, np.zeros_like(x))


def driver_cycle(k: int, period_s: float) -> bool:
    """Whether cycle ``k`` carries the driver request (its 50 ms cycle time)."""
    return k % max(1, round(0.05 / period_s)) == 0


def _car(bus_spec: str, period_s: float, stop: threading.Event, speed_mps: float,
         frame_time_s: float, t0: float) -> None:
    """Send each cycle's frames from ``t0 + k * period_s`` [s, time.monotonic] on."""
    db = load_database()
    tx = Sender(db)
    k = 0
    with open_bus(bus_spec) as bus:
        delay = t0 - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        while not stop.is_set():
            t = k * period_s
            slot = t0 + t
            driver = driver_cycle(k, period_s)
            frames = car_frames(tx, t, speed_mps, driver)
            for i, msg in enumerate(frames):
                if i == 4 and not driver:
                    # the driver request's slot stays free: the heading keeps its place
                    slot += frame_time_s
                bus.send(msg)
                if i == len(frames) - 1:
                    break
                # the next frame is still on the wire: it goes out one frame time later, on an
                # absolute schedule so that the sleeps' own errors do not add up over a cycle
                slot += frame_time_s
                delay = slot - time.monotonic()
                if delay > 0.0:
                    time.sleep(delay)
            k += 1
            delay = t0 + k * period_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)


class _PickupDelays:
    """Wraps a core's ``on_frame`` to record how long each PoseHeading waited between the
    car's send (the virtual bus stamps frames with time.time() on sending) and the node taking
    it from the bus: the time the latency does not see, if the node was busy or asleep."""

    def __init__(self, core: ControllerCore) -> None:
        self._on_frame = core.on_frame
        self._heading_id = core.db.spec("PoseHeading").frame_id
        self.delays_s: list[float] = []
        core.on_frame = self  # type: ignore[method-assign]

    def __call__(self, msg: can.Message, now_s: float) -> None:
        if msg.arbitration_id == self._heading_id:
            self.delays_s.append(time.time() - msg.timestamp)
        self._on_frame(msg, now_s)


def bench(cycles: int, period_s: float, speed_mps: float = SPEED_MPS, solver: str = "daqp",
          frame_time_s: float = FRAME_TIME_S, watch_host: bool = True,
          profile: str = "tubesteer", pose_latency_s: float = 0.0) -> dict:
    """One run of the loop; with ``watch_host``, beside it the watchers of
    :mod:`tools.host_stalls`, one per CPU, whose stalls the node's misses are matched to.
    ``pose_latency_s``: the node's belief of the pose's latency (its filter then replays the
    measurements since each pose, :mod:`controller.law.late_pose`; the car's poses are not
    late: what is measured is what the replay costs)."""
    path = bench_path(speed_mps * cycles * period_s)
    # one period everywhere (limiter step, loop, QP model): at 200 Hz this is a throughput test
    base = profile_defaults(profile)
    params = replace(base, limits=replace(base.limits, sample_time_s=period_s),
                     node=replace(base.node, sample_time_s=period_s),
                     mpc=replace(base.mpc, solver=solver, sample_time_s=period_s),
                     lookahead=replace(base.lookahead, solver=solver, sample_time_s=period_s),
                     estimator=replace(base.estimator, pose_latency_s=pose_latency_s))
    core = ControllerCore(path, params)
    core.prepare([speed_mps])
    pickup = _PickupDelays(core)
    spec = f"virtual:bench-{uuid.uuid4().hex}"
    stop = threading.Event()
    # Everything on one time line: the car's cycles start at t0 + k T (its heading 1.5 ms
    # later), the node's deadlines at t0 + (k + 1/2) T (so the heading completes a cycle's
    # inputs well before its deadline: the cycle is data-triggered), the watchers wake at
    # t0 + (k + 3/4) T, away from both. t0 leaves the watchers time to start.
    t0 = time.monotonic() + START_LEAD_S
    duration_s = cycles * period_s
    cpus = sorted(os.sched_getaffinity(0))
    # a stall is a wake-up later than 5 ms, or than half the period if that is shorter
    stall_s = min(host_stalls.STALL_S, 0.5 * period_s)
    watchers = (host_stalls.spawn(period_s, duration_s, t0 - 0.25 * period_s, cpus, stall_s)
                if watch_host else [])
    try:
        with open_bus(spec) as bus:
            car = threading.Thread(target=_car, daemon=True,
                                   args=(spec, period_s, stop, speed_mps, frame_time_s, t0))
            car.start()
            modes: Counter = Counter()
            stats = run_loop(bus, core, period_s=period_s, duration_s=duration_s,
                             start_s=t0 - 0.5 * period_s, keep_samples=cycles + 10,
                             on_cycle=lambda _: modes.update([core.mode.mode.name]))
            stop.set()
            car.join(timeout=5)
        host: dict | None = None
        if watch_host:
            try:
                host = _host_summary(host_stalls.collect(watchers, timeout_s=30.0),
                                     stats.late_s)
            except (RuntimeError, subprocess.TimeoutExpired, ValueError) as exc:
                # the node's run is measured all the same; the JSON says why the host part is not
                print(f"warning: host stall watchers: {exc}", flush=True)
                host = {"error": str(exc)}
    finally:
        host_stalls.stop(watchers)
    lat = np.array(stats.latencies_s) * 1e3
    wait = np.array(pickup.delays_s[10:] or [0.0]) * 1e3
    sends = np.array(stats.send_times_s)
    jitter = (np.diff(sends) - period_s) * 1e3 if sends.size > 1 else np.zeros(1)
    return {
        "profile": profile, "solver": solver, "period_ms": period_s * 1e3, "cycles": stats.cycles,
        "pose_latency_ms": pose_latency_s * 1e3,
        "mode": core.mode.mode.name,
        "reason": core.mode.reason.name, "modes": dict(modes),
        "latency_ms": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                       "max": float(lat.max())} if lat.size else {},
        "jitter_ms": {"p50": float(np.percentile(np.abs(jitter), 50)),
                      "p99": float(np.percentile(np.abs(jitter), 99)),
                      "max": float(np.abs(jitter).max())},
        "heading_pickup_ms": {"p50": float(np.percentile(wait, 50)),
                              "p99": float(np.percentile(wait, 99))},
        "frame_time_ms": frame_time_s * 1e3,
        "missed_deadlines": stats.missed_deadlines, "latency_samples": int(lat.size),
        "fallbacks": int(core.counts["fallbacks"]),
        "late_s": stats.late_s,
        "host": host,
    }


def _host_summary(host: list[host_stalls.WatchResult],
                  late_s: list[tuple[float, float]]) -> dict:
    """The watchers' misses and stalls, and how many of the node's late deadlines fall inside
    a stall that a watcher saw too (the machine held that watcher's CPU then).
    ``missed_deadlines`` is the watchers' sum: a stall on both CPUs at once counts twice."""
    stalls = [s for r in host for s in r.stalls]
    return {
        "watchers": [{"cpu": r.cpu, "wakeups": r.wakeups,
                      "missed_deadlines": r.missed_deadlines,
                      "late_p50_ms": r.late_p50_s * 1e3, "late_p99_ms": r.late_p99_s * 1e3,
                      "late_max_ms": r.late_max_s * 1e3, "stalls": r.stalls_total}
                     for r in host],
        "missed_deadlines": sum(r.missed_deadlines for r in host),
        "stalls": [[s.cpu, s.due_s, s.woke_s] for s in stalls],
        "node_late": len(late_s),
        "node_late_in_host_stalls": host_stalls.overlapping(late_s, stalls),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.loop_bench",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=30_000, help="cycles per run")
    parser.add_argument("--period-s", type=float, action="append", default=None,
                        help="loop period(s) to measure (default: 0.02 and 0.005)")
    parser.add_argument("--profile", choices=PROFILES, default="tubesteer",
                        help="the controller profile the node runs (default: %(default)s)")
    parser.add_argument("--solver", action="append", choices=("osqp", "daqp"), default=None,
                        help="QP solver(s) of the node (default: daqp, the node's default)")
    parser.add_argument("--cpu-latency-us", type=int, default=None, metavar="US",
                        help="hold a PM QoS request for at most US microseconds of CPU "
                             "wake-up latency (needs root; without it the loop is measured "
                             "all the same and the JSON says cpu_latency_held: false)")
    parser.add_argument("--frame-time-s", type=float, default=FRAME_TIME_S,
                        help="spacing of the car's frames [s] (default: one 8-byte frame at "
                             "500 kbit/s; 0 sends each cycle's frames in one burst, as a bus "
                             "cannot)")
    parser.add_argument("--no-host-watch", dest="watch_host", action="store_false",
                        help="run the loop without the host stall watchers beside it")
    parser.add_argument("--pose-latency-s", type=float, default=0.0,
                        help="the node's belief of the pose's latency [s] (default 0: its "
                             "filter alone; above 0 it replays the measurements since a pose)")
    parser.add_argument("--json", default="bench/loop.json", help="where to write the results")
    args = parser.parse_args(argv)
    base = profile_defaults(args.profile)
    try:  # the profile may bound it below the filter's own limit (its estimate's candidates)
        replace(base, estimator=replace(base.estimator, pose_latency_s=args.pose_latency_s))
    except ValueError as exc:
        parser.error(f"--pose-latency-s {args.pose_latency_s}: {exc}")
    if not (math.isfinite(args.frame_time_s) and 0.0 <= args.frame_time_s < 0.1 * min(
            args.period_s or [0.005])):
        parser.error("--frame-time-s must be >= 0 and well within the period")
    # the car drives its straight path once, and PoseX has the DBC's range
    farthest_m = next(s.maximum for s in load_database().spec("PosePosition").payload_signals
                      if s.name == "PoseX")
    if args.cycles * max(args.period_s or [0.02]) * SPEED_MPS > farthest_m:
        parser.error(f"--cycles {args.cycles}: the car would drive beyond PoseX's range "
                     f"({farthest_m / 1000:g} km at {SPEED_MPS:g} m/s)")
    results = {"machine": f"{platform.node()} {platform.machine()} {platform.processor()} "
                          f"Python {platform.python_version()}",
               "cpu_latency_us": args.cpu_latency_us, "cpu_latency_held": False, "runs": []}
    with contextlib.ExitStack() as stack:
        if args.cpu_latency_us is not None:
            refused = stack.enter_context(hold_cpu_latency(args.cpu_latency_us))
            # measured all the same, and the JSON says the request was not held
            results["cpu_latency_held"] = refused is None
            if refused:
                print(f"warning: --cpu-latency-us not held ({refused}); measuring without it",
                      flush=True)
        _measure(args, results)
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


def _measure(args: argparse.Namespace, results: dict) -> None:
    runs = [(solver, period) for solver in args.solver or ["daqp"]
            for period in args.period_s or [0.02, 0.005]]
    for solver, period in runs:
        r = bench(args.cycles, period, solver=solver, frame_time_s=args.frame_time_s,
                  profile=args.profile, watch_host=args.watch_host,
                  pose_latency_s=args.pose_latency_s)
        results["runs"].append(r)
        lat, jit = r["latency_ms"], r["jitter_ms"]
        print(f"{solver}: period {r['period_ms']:.0f} ms, {r['cycles']} cycles ({r['mode']}): "
              f"latency p50 {lat['p50']:.3f} ms p99 {lat['p99']:.3f} ms max {lat['max']:.3f} "
              f"ms; jitter p50 {jit['p50']:.3f} ms p99 {jit['p99']:.3f} ms max "
              f"{jit['max']:.3f} ms; missed deadlines {r['missed_deadlines']}; "
              f"modes {r['modes']}", flush=True)
        if r["host"] is not None and "error" not in r["host"]:
            h = r["host"]
            print(f"  host watchers: missed deadlines "
                  f"{[w['missed_deadlines'] for w in h['watchers']]} (per CPU), "
                  f"{len(h['stalls'])} stalls; node late {h['node_late']} times, "
                  f"{h['node_late_in_host_stalls']} inside a host stall", flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
