"""``python -m plant_emulator run``: the plant emulator as a node on a CAN bus.

    python -m plant_emulator run --bus SPEC --scenario FILE.toml [--realtime | --lockstep]
                                 [--duration S] [--truth FILE_OR_ADDR] [--key-file FILE
                                 [--freshness-file FILE] [--accepted-file FILE]]

``--scenario`` is a TOML file; only its plant tables are read (see :mod:`plant_emulator.config`).
``--truth`` writes the ground truth as JSON lines to a file, or as JSON datagrams to
``udp://HOST:PORT`` (unicast). ``--key-file`` gives the EPS the controller's key: it then
follows authenticated SteeringCommand frames only and signs the driver's requests
(:mod:`dbc.secoc`); ``--freshness-file`` keeps the requests' freshness across restarts, and
``--accepted-file`` the commands' freshness the EPS has taken, so that after a restart no
command taken before is taken again. Lockstep (the default)
runs in simulated time, waiting each 20 ms cycle for the controller's SteeringCommand; real time
is paced by the wall clock. On exit it prints a JSON summary; a bad scenario or option exits
with status 2 and a message naming the problem.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

import can

from dbc.bus import open_bus
from dbc.secoc import (
    AcceptedFreshness,
    FreshnessError,
    FreshnessReservation,
    KeyFileError,
    read_key,
)
from plant_emulator.config import PlantConfigError, load_plant_config
from plant_emulator.node import PlantNode
from plant_emulator.shells import run_lockstep, run_realtime
from plant_emulator.truth_sink import open_truth_sink


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m plant_emulator",
                                     description="The plant emulator (the car) on a CAN bus.")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser(
        "run", help="run the plant on a bus",
        description="Run the plant emulator (the car: vehicle, tyres, steering actuator and "
                    "sensors) as a node on a CAN bus: it sends the car's sensor frames and "
                    "follows the controller's SteeringCommand frames. Lockstep (the default) "
                    "runs in simulated time, one command cycle at a time; --realtime is paced "
                    "by the wall clock. Prints a JSON summary on exit; a bad scenario or option "
                    "exits with status 2 and a message naming it.")
    run.add_argument("--bus", default="virtual", metavar="SPEC",
                     help="bus spec, e.g. virtual:NAME, socketcan:vcan0 (default: virtual)")
    run.add_argument("--bitrate", type=int, default=None, help="bit rate for the interface")
    run.add_argument("--scenario", required=True, metavar="FILE.toml",
                     help="scenario TOML file (only its plant tables are read)")
    mode = run.add_mutually_exclusive_group()
    mode.add_argument("--realtime", action="store_true", help="pace by the wall clock")
    mode.add_argument("--lockstep", action="store_true",
                      help="simulated time, one command cycle at a time (default)")
    run.add_argument("--duration", type=float, default=30.0, metavar="S",
                     help="simulated seconds to run (default: 30)")
    run.add_argument("--truth", default=None, metavar="FILE_OR_ADDR",
                     help="ground truth to a JSON-lines FILE or to udp://HOST:PORT")
    run.add_argument("--key-file", default=None, metavar="FILE",
                     help="the SecOC key (32 hex digits, mode 0600): follow authenticated "
                          "SteeringCommand frames only (default: no authentication)")
    run.add_argument("--freshness-file", default=None, metavar="FILE",
                     help="with --key-file: where the freshness of the driver's requests is "
                          "reserved, so that a restart never reuses a value (default: from 0)")
    run.add_argument("--accepted-file", default=None, metavar="FILE",
                     help="with --key-file: where the commands' freshness taken is recorded, so "
                          "that after a restart no command taken before is taken again")
    run.add_argument("--command-wait", type=float, default=0.5, metavar="S",
                     help="lockstep: wall seconds to wait for each command (default: 0.5)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if not (args.duration > 0.0) or args.duration == float("inf"):
        print(f"--duration must be a positive number of seconds, got {args.duration}",
              file=sys.stderr)
        return 2
    if not (args.command_wait > 0.0):
        print(f"--command-wait must be positive, got {args.command_wait}", file=sys.stderr)
        return 2
    try:
        config = load_plant_config(args.scenario)
    except PlantConfigError as exc:
        print(f"scenario refused: {exc}", file=sys.stderr)
        return 2
    try:
        key = read_key(args.key_file) if args.key_file else None
    except KeyFileError as exc:
        print(f"--key-file: {exc}", file=sys.stderr)
        return 2
    for name in ("freshness_file", "accepted_file"):
        if getattr(args, name) and key is None:
            print(f"--{name.replace('_', '-')} needs --key-file: there is nothing to keep "
                  f"fresh", file=sys.stderr)
            return 2
    if args.accepted_file and args.freshness_file and (
            Path(args.accepted_file).resolve() == Path(args.freshness_file).resolve()):
        print("--accepted-file must not be the --freshness-file: each keeps its own count",
              file=sys.stderr)
        return 2
    try:
        accepted = AcceptedFreshness(args.accepted_file) if args.accepted_file else None
    except (ValueError, OSError) as exc:
        print(f"--accepted-file: {exc}", file=sys.stderr)
        return 2
    try:
        freshness = (FreshnessReservation(Path(args.freshness_file)) if args.freshness_file
                     else None)
        node = PlantNode(config, key=key, freshness=freshness, accepted=accepted)
    except FreshnessError as exc:  # the first block is reserved before the bus is opened
        print(f"--freshness-file: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the record is written once before the bus is opened
        print(f"--accepted-file: {exc}", file=sys.stderr)
        return 2
    try:
        truth = open_truth_sink(args.truth) if args.truth else None
    except (OSError, ValueError) as exc:
        print(f"--truth {args.truth!r}: {exc}", file=sys.stderr)
        return 2
    try:
        bus = open_bus(args.bus, bitrate=args.bitrate)
    except (ValueError, OSError, ImportError, can.CanError) as exc:
        print(f"--bus {args.bus!r}: {exc}", file=sys.stderr)
        return 2
    try:
        if args.realtime:
            summary = run_realtime(bus, node, duration_s=args.duration, truth=truth)
        else:
            summary = run_lockstep(bus, node, duration_s=args.duration,
                                   command_wait_s=args.command_wait, truth=truth)
    finally:
        bus.shutdown()
        if truth is not None:
            truth.close()
    print(json.dumps(asdict(summary), sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
