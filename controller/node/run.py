"""``python -m controller run``: the controller node on a CAN bus, in real time.

    python -m controller run --bus SPEC --path FILE.csv [--config FILE.toml]
                             [--profile tubesteer|paper] [--tube KIND] [--duration S]
                             [--internals FILE.jsonl [--internals-max-mb MB]]
                             [--cpu-latency-us US]

Checks the command line's own values first (:func:`check_arguments`: finite, positive, bounded),
then loads and checks the path and the configuration, builds the MPC's speed points (no set
computation inside the loop) and opens the ``--internals`` file, all before it opens the bus: a
bad value or file is refused with one line naming the argument, line or field, exit status 2.
Then it runs the 20 ms loop of :mod:`controller.node.clock` until SIGINT or SIGTERM (or
``--duration``). On the way out it sends a last, not enabled, SteeringCommand and shuts the bus
down. Under systemd it tells the service manager READY, WATCHDOG, STATUS and STOPPING
(:mod:`controller.node.sd_notify`, ``deploy/tubesteer-controller.service``) and logs its mode
changes through stdlib logging to the journal.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import can

from controller.law.design_cache import load_designs
from controller.law.mpc_config import PROFILE_TUBES, PROFILES, TubeKind
from controller.law.path import CURVATURE_HALF_WINDOW_M
from controller.law.path_file import load_csv
from controller.node.authentication import command_authentication, request_record
from controller.node.clock import run_loop
from controller.node.core import ControllerCore
from controller.node.cpu_latency import check_cpu_latency_us, hold_cpu_latency
from controller.node.identity import design_key
from controller.node.internals_log import InternalsLog
from controller.node.params import (
    ControllerParams,
    ParamsError,
    load_params,
    profile_defaults,
    with_tube,
)
from controller.node.realtime_options import apply_realtime, check_fifo_priority, parse_cpus
from controller.node.sd_notify import Notifier, ServiceReport
from dbc.bus import BusSpec, open_bus
from dbc.node_signals import stop_on_signals

log = logging.getLogger(__name__)

#: what ``python -m controller run --help`` says the command does
DESCRIPTION = (
    "Run the controller node on a CAN bus in real time: it reads the plant's frames, runs the "
    "MPC every 20 ms and sends SteeringCommand frames until SIGINT or SIGTERM (or --duration). "
    "The path and the configuration are checked, and the MPC's speed points built, before the "
    "bus is opened; a bad file or value exits with status 2 and a message naming it. On the "
    "way out a last, not enabled, SteeringCommand is sent.")


#: the longest ``--duration`` [s]: a day (without ``--duration`` the node runs until a signal)
MAX_DURATION_S = 86400.0
#: the highest speed a command line may ask for [m/s]: 360 km/h, the plant emulator's own bound
MAX_SPEED_MPS = 100.0
#: the largest ``--internals-max-mb``: 100 GB
MAX_INTERNALS_MB = 100_000.0
#: the highest ``--bitrate`` [bit/s]: classical CAN's
MAX_BITRATE_BPS = 1_000_000


def profile_tubes_text() -> str:
    """Which tubes belong to which profile, for a ``--tube`` help text."""
    return "; ".join(f"{p}: {', '.join(k.value for k in PROFILE_TUBES[p])}" for p in PROFILES)


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """The options that say which configuration and which speed points (shared with
    ``controller prepare``)."""
    parser.add_argument("--config", default=None, metavar="FILE.toml",
                        help="controller configuration TOML (see controller/node/params.py)")
    parser.add_argument("--profile", choices=PROFILES, default=None,
                        help="controller profile: tubesteer or paper (default: the config "
                             "file's, else tubesteer); the file is laid over its defaults")
    parser.add_argument("--tube", choices=[k.value for k in TubeKind], default=None,
                        help=f"tube of the profile's MPC ({profile_tubes_text()}; none is the "
                             "conventional MPC); overrides the config file")
    parser.add_argument("--speeds", default=None, metavar="LOW:HIGH",
                        help="speeds [m/s] to prepare before the loop, e.g. 10:25 "
                             "(default: the path's speed range, or the whole grid)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bus", default="virtual", metavar="SPEC",
                        help="bus spec: virtual[:NAME], socketcan:can0, udp_multicast, "
                             "INTERFACE:CHANNEL, config[:SECTION] (default: virtual)")
    parser.add_argument("--bitrate", type=int, default=None, metavar="BPS",
                        help="bit rate, where settable")
    parser.add_argument("--path", required=True, metavar="FILE.csv",
                        help="reference path CSV: header x_m,y_m[,speed_mps] in the pose frame; "
                             "a recorded track's scatter of points is read and averaged out "
                             "(repeated points are refused)")
    add_config_arguments(parser)
    parser.add_argument("--design", default=None, metavar="FILE.npz",
                        help="load the offline design from this file (python -m controller "
                             "prepare) instead of building it; refused if it was built from "
                             "another configuration")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after this many seconds (default: run until SIGINT/SIGTERM)")
    parser.add_argument("--internals", default=None, metavar="FILE.jsonl",
                        help="write each cycle's internals as JSON lines to this file")
    parser.add_argument("--internals-max-mb", type=float, default=100.0, metavar="MB",
                        help="rotate the internals file to FILE.jsonl.1 when it reaches this "
                             "size (default 100 MB: about 15 minutes of cycles)")
    parser.add_argument("--sched-fifo", type=int, default=None, metavar="PRIO",
                        help="run under SCHED_FIFO at this priority (1-99; needs root or "
                             "CAP_SYS_NICE; see controller/node/realtime_options.py)")
    parser.add_argument("--cpu-affinity", default=None, metavar="CPUS",
                        help="pin the node to these CPUs: 3, 2,3 or 0-3")
    parser.add_argument("--lock-memory", action="store_true",
                        help="lock the node's memory into RAM (mlockall: no page faults in "
                             "the loop; needs root or a memlock limit)")
    parser.add_argument("--shadow", action="store_true",
                        help="shadow mode: estimate, solve and record as if steering, but send "
                             "every command not enabled (ControllerStatus SHADOW); the driver "
                             "steers. Also [node] shadow = true in the config file")
    parser.add_argument("--cpu-latency-us", type=int, default=None, metavar="US",
                        help="hold a Linux PM QoS request for at most US microseconds of CPU "
                             "wake-up latency while running (0: idle CPUs poll; needs root; "
                             "see controller/node/cpu_latency.py)")


def load_config(path: str | Path | None, profile: str | None = None) -> ControllerParams:
    """The controller's parameters: the file laid over its profile's defaults, or over
    ``profile``'s when given (the file's ``[mpc] profile`` is then overridden); without a file
    the defaults of ``profile`` (tubesteer if None)."""
    if path is None:
        return profile_defaults(profile or "tubesteer")
    return load_params(path, profile=profile)


def with_tube_argument(params: ControllerParams, tube: str | None) -> ControllerParams:
    """:func:`controller.node.params.with_tube` for ``--tube``: the error names the flag."""
    try:
        return with_tube(params, tube)
    except ParamsError as exc:
        raise ParamsError(f"--{exc}") from None


def config_from_arguments(args: argparse.Namespace) -> ControllerParams:
    """The configuration ``--config``, ``--profile``, ``--tube`` (and ``--shadow``) say."""
    params = with_tube_argument(load_config(args.config, args.profile), args.tube)
    if getattr(args, "shadow", False):
        params = replace(params, node=replace(params.node, shadow=True))
    return params


def profile_mpc(params: ControllerParams) -> tuple[TubeKind, int]:
    """The tube and the horizon of the MPC ``params``'s profile runs."""
    mpc = params.lookahead if params.profile == "tubesteer" else params.mpc
    return mpc.tube, mpc.horizon


def check_arguments(args: argparse.Namespace) -> None:
    """The command line's own values, before any file or bus is opened: a ValueError whose
    message names the argument."""
    duration = args.duration
    if duration is not None and not (math.isfinite(duration) and 0.0 < duration <= MAX_DURATION_S):
        raise ValueError(f"--duration {duration}: want a finite number of seconds, "
                         f"0 < S <= {MAX_DURATION_S:g} (leave it out to run until a signal)")
    cap = args.internals_max_mb
    if not (math.isfinite(cap) and 0.001 <= cap <= MAX_INTERNALS_MB):
        raise ValueError(f"--internals-max-mb {cap}: want 0.001 <= MB <= {MAX_INTERNALS_MB:g}")
    if args.bitrate is not None and not 0 < args.bitrate <= MAX_BITRATE_BPS:
        raise ValueError(f"--bitrate {args.bitrate}: want 0 < BPS <= {MAX_BITRATE_BPS}")
    if args.cpu_latency_us is not None:
        try:
            check_cpu_latency_us(args.cpu_latency_us)
        except ValueError as exc:
            raise ValueError(f"--cpu-latency-us: {exc}") from None
    if args.sched_fifo is not None:
        try:
            check_fifo_priority(args.sched_fifo)
        except ValueError as exc:
            raise ValueError(f"--sched-fifo: {exc}") from None
    if args.cpu_affinity is not None:
        try:
            parse_cpus(args.cpu_affinity)
        except ValueError as exc:
            raise ValueError(f"--cpu-affinity {exc}") from None
    _speed_range(args.speeds)
    if args.design and args.speeds:
        raise ValueError("--speeds with --design: the design file holds the speed points it "
                         "was built for (give --speeds to controller prepare)")
    try:
        BusSpec.parse(args.bus)
    except ValueError as exc:
        raise ValueError(f"--bus {args.bus!r}: {exc}") from None


def _speed_range(arg: str | None) -> tuple[float, float] | None:
    """``--speeds LOW:HIGH`` [m/s] (one speed: LOW), or None without it; ValueError naming it."""
    if not arg:
        return None
    lo, _, hi = arg.partition(":")
    try:
        lo_v, hi_v = float(lo), float(hi or lo)
    except ValueError:
        lo_v = hi_v = math.nan
    if not (math.isfinite(lo_v) and math.isfinite(hi_v) and 0 < lo_v <= hi_v <= MAX_SPEED_MPS):
        raise ValueError(f"--speeds {arg!r}: want LOW:HIGH in m/s, "
                         f"0 < LOW <= HIGH <= {MAX_SPEED_MPS:g}")
    return lo_v, hi_v


def speed_points(arg: str | None, path_speeds: list[float] | None) -> list[float] | None:
    """The speeds [m/s] to build: ``--speeds``'s, else those of the path (and 2 m/s beside),
    else None (the whole grid)."""
    given = _speed_range(arg)
    if given is not None:
        lo_v, hi_v = given
        n = max(1, int((hi_v - lo_v) / 0.5) + 1)
        return [lo_v + (hi_v - lo_v) * i / max(n - 1, 1) for i in range(n)]
    if path_speeds:
        return [max(min(path_speeds) - 2.0, 0.5), *path_speeds, max(path_speeds) + 2.0]
    return None


def main(args: argparse.Namespace) -> int:
    try:
        check_arguments(args)
        path = load_csv(args.path)
        setup = config_from_arguments(args)
        speeds = None if path.speed_mps is None else sorted(set(float(v) for v in path.speed_mps))
        prepare = speed_points(args.speeds, speeds)
        # the key before anything is built or opened: a refused key file is one line, exit 2
        core = ControllerCore(path, setup, authentication=command_authentication(setup.secoc),
                              accepted=request_record(setup.secoc))
        t0 = time.perf_counter()
        if args.design:
            built = core.law.add_designs(load_designs(args.design, design_key(setup)))
        else:
            built = core.prepare(prepare)  # an impossible W or limit is refused here
        internals = _open_internals(args.internals, args.internals_max_mb)
    except (ValueError, ParamsError, OSError) as exc:  # DesignCacheError is a ValueError
        print(f"error: {exc}", file=sys.stderr)
        return 2
    tube, horizon = profile_mpc(setup)
    print(f"{'loaded' if args.design else 'prepared'} {built} speed points in "
          f"{time.perf_counter() - t0:.1f} s; profile {setup.profile}, tube {tube.value}, "
          f"N = {horizon}{'; shadow mode: never steers' if setup.node.shadow else ''}",
          file=sys.stderr)
    if path.curvature_half_window_m > CURVATURE_HALF_WINDOW_M:
        print(f"path {args.path}: its points scatter by about {path.point_scatter_m * 1e3:.0f} mm "
              f"across it; curvature fitted over +-{path.curvature_half_window_m:.1f} m",
              file=sys.stderr)
    try:
        bus = open_bus(args.bus, bitrate=args.bitrate)
    except (ValueError, OSError, ImportError, can.CanError) as exc:
        if internals is not None:
            internals.close()
        print(f"error: --bus {args.bus!r}: {exc}", file=sys.stderr)
        return 2
    realtime = apply_realtime(
        args.sched_fifo, None if args.cpu_affinity is None else parse_cpus(args.cpu_affinity),
        args.lock_memory)
    if realtime.applied:
        print(f"real time: {', '.join(realtime.applied)}", file=sys.stderr)
    for refused in realtime.refused:
        print(f"warning: not applied: {refused}", file=sys.stderr)
    stop = threading.Event()
    # systemd (Type=notify): ready now that the bus is open and the design built
    notifier = Notifier()
    report = ServiceReport(notifier, setup.node.sample_time_s)
    notifier.ready(core.mode.mode.name)
    mode = core.mode.mode

    def on_cycle(now: float) -> None:
        nonlocal mode
        if core.mode.mode is not mode:
            log.log(logging.WARNING if core.mode.mode.name == "FAULT" else logging.INFO,
                    "mode %s -> %s (%s)", mode.name, core.mode.mode.name,
                    core.mode.reason.name)
            mode = core.mode.mode
        report.on_cycle(now, mode.name)
        if internals is not None and core.last_record is not None:
            internals.write_line(json.dumps(core.last_record.as_dict()))

    qos = (hold_cpu_latency(args.cpu_latency_us) if args.cpu_latency_us is not None
           else contextlib.nullcontext())
    try:
        with stop_on_signals(stop), qos as refused:
            if refused:
                print(f"warning: --cpu-latency-us not held: {refused}", file=sys.stderr)
            stats = run_loop(bus, core, period_s=setup.node.sample_time_s, stop=stop,
                             duration_s=args.duration, on_cycle=on_cycle)
    finally:
        notifier.stopping()
        # the last frame keeps the loop's spacing from the last cycle's command
        time.sleep(0.5 * setup.node.sample_time_s)
        for frame in core.shutdown_frames(time.monotonic()):
            with contextlib.suppress(can.CanError):
                bus.send(frame)
        bus.shutdown()
        notifier.close()
        if internals is not None:
            internals.close()
    summary = {"cycles": stats.cycles, "missed_deadlines": stats.missed_deadlines,
               "frames_in": stats.frames_in, "deferred_frames": stats.deferred_frames,
               "send_errors": stats.send_errors, "rejected": dict(core.monitor.rejected),
               "counts": dict(core.counts), "mode": core.mode.mode.name}
    print(json.dumps(summary))
    return 0


def _open_internals(name: str | None, max_mb: float) -> InternalsLog | None:
    """The ``--internals`` JSON-lines file, opened for writing with its size cap (None without
    it); a ValueError naming the argument if it cannot be."""
    if not name:
        return None
    try:
        return InternalsLog(name, round(max_mb * 1e6))  # closed by main, after the loop
    except OSError as exc:
        raise ValueError(f"--internals {name!r}: cannot write: {exc.strerror or exc}") from None
