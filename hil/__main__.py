"""``python -m hil``: run, record and judge experiments.

    python -m hil run --scenario NAME_OR_FILE --controller robust|conventional
                      [--profile tubesteer|paper] [--tube KIND] [--config FILE.toml]
                      [--speed-kmh V] --out DIR
    python -m hil paper --out DIR        the paper's matrix: six scenarios x both profiles x
                                         robust and conventional (--profile restricts it)
    python -m hil list                   the packaged scenarios
    python -m hil recover IN OUT         a recording cut short (the recorder killed) rewritten
                                         as a complete MCAP file, saying what it kept
    python -m hil campaign SPEC.toml --out DIR [--workers N | --scheduler ADDRESS]
                                         a Monte-Carlo or sweep study on Dask (hil/campaign.py)
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from types import ModuleType

from mcap.records import Header

from controller.law.mpc_config import PROFILES
from controller.law.tube import EmptySetError
from controller.node.params import ControllerParams, ParamsError
from controller.node.run import load_config
from dbc.bus import BusSpec
from hil import campaign
from hil.harness import (
    LockstepBusError,
    RunData,
    RunSpec,
    RunSpecError,
    robust_tubes,
    run_lockstep,
)
from hil.mcap_reader import RecordScan
from hil.mcap_recover import recover_recording
from hil.paper import paper_report
from hil.realtime import BusOpenError, run_processes
from hil.report import run_metrics, write_json
from hil.scenario import PAPER_MATRIX, ScenarioError, available, load_scenario, with_speed

DESCRIPTION = ("Run, record and judge the controller's experiments: the plant emulator and the "
               "controller node on one CAN bus, every frame recorded to MCAP, each run judged "
               "from the recording and the plant's ground truth.")
RUN_DESCRIPTION = (
    "Run one scenario with one controller and judge it: lockstep in this process on a virtual "
    "bus (deterministic, faster than real time), or with --realtime as separate processes on a "
    "shared bus. Writes DIR/traffic.mcap (every frame, the ground truth, the controller's "
    "internals), DIR/report.json and DIR/run.png. A bad value exits with status 2 and one "
    "line naming the argument.")
PAPER_DESCRIPTION = (
    "Run the paper's matrix (six scenarios x the profiles x the robust and the conventional "
    "controller), lockstep, and write each run's recording and report, summary.json, the "
    "figures and report.md, which judges the paper's claims for each profile.")
LIST_DESCRIPTION = "List the packaged scenarios: name, group and description."
FAULTS_DESCRIPTION = (
    "Run the fault catalogue (hil/fault_catalogue.toml, or --catalogue FILE): each case injects "
    "faults into a lockstep run of the base scenario (lost, late, duplicated, reordered, "
    "corrupted, frozen or replayed frames, stuck or biased sensor values, a silent node, a "
    "babbling or forging sender, an EPS fault; inside the controller a QP solver that fails and "
    "a filter state gone NaN) and is judged against the reaction it states: "
    "detection time, modes and EPS states, worst e_y, commands beyond 25 deg / 15 deg/s (must "
    "be none), frames the recorder lost (none). Writes DIR/faults.md and DIR/faults.json; exits "
    "1 if a case fails.")
RECOVER_DESCRIPTION = (
    "Rewrite a recording that ends before its summary (the recorder was killed) as a complete "
    "MCAP file: every message up to the last complete chunk, in order, with its schemas, "
    "channels and metadata, and the summary that tools which seek need; says how many messages "
    "it kept. A complete recording is copied. A bad IN or OUT exits with status 2 and one line "
    "naming it.")


#: the longest ``hil run --duration`` [s]: an hour of driving (a lockstep run keeps every
#: cycle in memory, about 0.25 MB a simulated second, and runs at some 7 times real time)
MAX_DURATION_S = 3600.0


class UsageError(ValueError):
    """A command-line value that cannot be used; the message names the argument."""


def out_dir(text: str) -> Path:
    """``--out``: the directory (made if need be) once a file can be written in it, else a
    UsageError naming the argument."""
    out = Path(text)
    _writable_dir(out, f"--out {text}", make=True)
    return out


def _writable_dir(directory: Path, argument: str, make: bool = False) -> None:
    """A UsageError naming ``argument`` unless a file can be made in ``directory`` (made first
    if ``make``)."""
    try:
        if make:
            directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=directory):
            pass
    except OSError as exc:
        raise UsageError(f"{argument}: cannot write there: {exc.strerror or exc}") from None


def _run_one(scenario_name: str, spec: RunSpec, out: Path, bus: str | None = None,
             external_controller: bool = False, duration_s: float | None = None,
             setup: ControllerParams | None = None,
             speed_mps: float | None = None, realtime: bool = True) -> tuple[RunData, dict]:
    scenario = load_scenario(scenario_name)
    if speed_mps is not None:
        scenario = with_speed(scenario, speed_mps)
    if duration_s is not None:
        scenario = replace(scenario, duration_s=duration_s)
    if bus is None or not realtime:
        data = run_lockstep(scenario, spec, out, setup=setup, bus=bus)
    else:
        data = run_processes(scenario, spec, out, bus, setup=setup,
                             external_controller=external_controller)
    metrics = run_metrics(data)
    write_json(metrics, out / "report.json")
    plots = _plots()
    if plots is not None:
        plots.run_figure(data, out)
    return data, metrics


@functools.cache
def _plots() -> ModuleType | None:
    """:mod:`hil.plots`, or None (said once, with the extra to install) without matplotlib:
    the runs and their reports do not need it, only the figures."""
    try:
        from hil import plots
    except ImportError as exc:
        print(f"warning: no figures ({exc}): they need matplotlib, "
              f"pip install 'tubesteer[hil]'", file=sys.stderr)
        return None
    return plots


def _setup(config: str | None, profile: str | None) -> ControllerParams | None:
    """The config file laid over ``profile``'s defaults (its own profile's if None); None
    without a file."""
    if config is None:
        return None
    try:
        return load_config(config, profile)
    except ParamsError as exc:
        raise UsageError(f"--config: {exc}") from None


def _spec(controller: str, tube: str | None, disturbance: str | None, profile: str,
          shadow: bool = False) -> RunSpec:
    """The RunSpec, or a UsageError naming the argument RunSpec refuses."""
    try:
        return RunSpec(controller, tube, disturbance, profile, shadow)
    except RunSpecError as exc:
        raise UsageError(f"--{exc.field} {exc.reason}") from None


def cmd_run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    if args.realtime and args.bus is None:
        print("error: --realtime needs --bus SPEC (a bus that separate processes share: "
              "socketcan:vcan0, or udp_multicast in a network namespace)", file=sys.stderr)
        return 2
    if args.external_controller and not args.realtime:
        print("error: --external-controller needs --bus SPEC --realtime", file=sys.stderr)
        return 2
    duration = args.duration
    if duration is not None and not (math.isfinite(duration) and 0.0 < duration <= MAX_DURATION_S):
        raise UsageError(f"--duration {duration}: want a finite number of seconds, "
                         f"0 < S <= {MAX_DURATION_S:g}")
    if args.bus is not None:
        try:
            BusSpec.parse(args.bus)
        except ValueError as exc:
            raise UsageError(f"--bus {args.bus!r}: {exc}") from None
    setup = _setup(args.config, args.profile)
    profile = setup.profile if setup is not None else args.profile or "tubesteer"
    spec = _spec(args.controller, args.tube, args.disturbance, profile, args.shadow)
    speed = None if args.speed_kmh is None else args.speed_kmh / 3.6  # with_speed checks it
    out = out_dir(args.out)
    try:
        _, m = _run_one(args.scenario, spec, out, args.bus, args.external_controller,
                        args.duration, setup, speed, realtime=args.realtime)
    except (BusOpenError, LockstepBusError) as exc:
        raise UsageError(f"--bus {args.bus!r}: {exc}") from None
    print(f"{m['scenario']} / {m['label']}: max|e_y| {m['max_abs_e_y_m']:.3f} m, "
          f"max|a_y| {m['max_abs_a_y_mps2']:.2f} m/s^2 ({m['time_above_0p4g_s']:.2f} s above "
          f"0.4 g; the path's own {m['path_time_above_0p4g_s']:.2f} s), max|delta| "
          f"{m['max_abs_command_deg']:.2f} deg, max|rate| "
          f"{m['max_abs_command_rate_degps']:.2f} deg/s  [{time.perf_counter() - t0:.1f} s]")
    if spec.shadow:
        s = m["shadow"]
        print(f"shadow: the driver steered (max|e_y| above is the driver's); the controller's "
              f"plan against the driver's wheel over {s['cycles']} cycles: RMS "
              f"{s['rms_difference_deg']:.2f} deg, max {s['max_difference_deg']:.2f} deg")
    figure = f", {out / 'run.png'}" if (out / 'run.png').exists() else ""
    print(f"wrote {out / 'traffic.mcap'}, {out / 'report.json'}{figure}")
    return 0


def _progress(i: int, n: int, label: str, t0: float) -> None:
    width = 30
    done = int(width * i / n)
    sys.stderr.write(f"\r[{'#' * done}{'.' * (width - done)}] {i}/{n} "
                     f"{time.perf_counter() - t0:5.1f} s  {label:<56}")
    sys.stderr.flush()


def paper_profiles(args: argparse.Namespace) -> tuple[str, ...]:
    """The profiles ``hil paper`` runs: ``--profile``'s, else the config file's (its
    ``[mpc] profile``, tubesteer if it names none), else both."""
    if args.profile:
        return (args.profile,)
    setup = _setup(args.config, None)
    return PROFILES if setup is None else (setup.profile,)


def cmd_paper(args: argparse.Namespace) -> int:
    profiles = paper_profiles(args)
    plan = []
    for profile in profiles:
        setup = _setup(args.config, profile)
        plan += [(_spec("robust", args.tube, args.disturbance, profile), setup),
                 (_spec("conventional", None, args.disturbance, profile), setup)]
    out = out_dir(args.out)
    jobs = [(s, spec, setup) for s in PAPER_MATRIX for spec, setup in plan]
    runs: list[RunData] = []
    metrics: list[dict] = []
    t0 = time.perf_counter()
    for i, (name, spec, setup) in enumerate(jobs):
        _progress(i, len(jobs), f"{name} {spec.run_id}", t0)
        data, m = _run_one(name, spec, out / name / spec.run_id, setup=setup)
        runs.append(data)
        metrics.append(m)
    _progress(len(jobs), len(jobs), "figures", t0)
    figures = []
    plots = _plots()
    for profile in profiles if plots is not None else ():
        figures += plots.paper_figures([r for r in runs if r.spec.profile == profile],
                                       out / "figures" / profile)
    elapsed = time.perf_counter() - t0
    sys.stderr.write("\n")
    (out / "summary.json").write_text(json.dumps(metrics, indent=2, default=str) + "\n")
    report = paper_report(metrics, figures, out, elapsed, profiles)
    (out / "report.md").write_text(report)
    print(f"{len(jobs)} runs in {elapsed:.1f} s; report: {out / 'report.md'}")
    return 0


def cmd_faults(args: argparse.Namespace) -> int:
    from hil.fault_matrix import CatalogueError, load_catalogue, run_matrix, write_outputs

    out = out_dir(args.out)
    try:
        catalogue = load_catalogue(args.catalogue)
    except CatalogueError as exc:
        raise UsageError(f"--catalogue: {exc}") from None
    if (problem := campaign.workers_error(args.workers)) is not None:
        raise UsageError(problem)
    workers = campaign.default_workers() if args.workers is None else args.workers
    setup = _setup(args.config, args.profile)
    profile = setup.profile if setup is not None else args.profile or "tubesteer"
    spec = _spec(args.controller, args.tube, args.disturbance, profile)
    t0 = time.perf_counter()
    count = len(catalogue.cases)

    done = 0

    def on_row(row: dict) -> None:
        nonlocal done
        done += 1
        _progress(done, count, f"{row['fault']}: {row['verdict']}", t0)

    try:
        rows = run_matrix(catalogue, spec, on_row, setup=setup, workers=workers)
    except CatalogueError as exc:
        raise UsageError(f"--catalogue: {exc}") from None
    sys.stderr.write("\n")
    write_outputs(rows, catalogue, spec.run_id, out)
    passed = sum(r["verdict"] == "pass" for r in rows)
    print(f"{passed} of {len(rows)} fault cases pass in {time.perf_counter() - t0:.1f} s; "
          f"{out / 'faults.md'}, {out / 'faults.json'}")
    return 0 if passed == len(rows) else 1


def cmd_list(_: argparse.Namespace) -> int:
    for name in available():
        s = load_scenario(name)
        print(f"{name:<34} {s.group:<7} {s.description}")
    return 0


def recover_input(text: str) -> Path:
    """``IN``: a readable MCAP file with at least its header, else a UsageError naming it."""
    scan = RecordScan(text)
    records = scan.records()
    try:
        first = next(records, None)
    except OSError as exc:
        raise UsageError(f"IN {text}: cannot read it: {exc.strerror or exc}") from None
    except ValueError:
        raise UsageError(f"IN {text}: not an MCAP file (it does not start with the MCAP "
                         f"magic)") from None
    finally:
        records.close()
    if not isinstance(first, Header):
        raise UsageError(f"IN {text}: nothing to recover: {scan.problem}")
    return Path(text)


def recover_output(text: str, source: Path) -> Path:
    """``OUT``: a file that can be written and is not ``IN``, else a UsageError naming it."""
    out = Path(text)
    if out.is_dir():
        raise UsageError(f"OUT {text}: is a directory; name the file to write")
    if out.exists() and out.samefile(source):
        raise UsageError(f"OUT {text}: is IN; write the recovered recording to another file")
    _writable_dir(out.parent, f"OUT {text}")
    return out


def cmd_recover(args: argparse.Namespace) -> int:
    source = recover_input(args.input)
    out = recover_output(args.output, source)
    try:
        kept = recover_recording(source, out)
    except OSError as exc:
        print(f"error: recovering {source} into {out}: {exc}", file=sys.stderr)
        return 1
    topics = ", ".join(f"{t} {n}" for t, n in sorted(kept.messages_by_topic.items()))
    print(f"{source}: complete, with its footer" if kept.complete else kept.problem)
    print(f"kept {kept.messages} messages{f' ({topics})' if topics else ''}, {kept.metadata} "
          f"metadata records, {kept.attachments} attachments; wrote {out}")
    return 0


def _tube_help() -> str:
    tubes = "; ".join(f"{p}: {', '.join(robust_tubes(p))}" for p in PROFILES)
    return (f"the robust controller's tube, one of its profile's ({tubes}; the first is the "
            "default); the conventional controller has none")


def _controller_arguments(parser: argparse.ArgumentParser, what: str, config_help: str) -> None:
    parser.add_argument("--profile", choices=PROFILES, default=None,
                        help=f"tubesteer: the actuator- and road-aware MPC; paper: SAE "
                             f"2019-01-0693 as published (default: {what})")
    parser.add_argument("--tube", choices=sorted({t for p in PROFILES for t in robust_tubes(p)}),
                        default=None, help=_tube_help())
    parser.add_argument("--config", default=None, metavar="FILE.toml",
                        help="controller configuration (controller/node/params.py), laid over "
                             f"the profile's defaults; {config_help}")
    parser.add_argument("--disturbance", choices=("per_sample", "continuous"), default=None,
                        help="paper profile only: how Table 1's W is read: a box per 20 ms "
                             "sample (default for the paper tube) or a bound on the continuous "
                             "w(t) (default for the rigorous tube, which has no tube for the "
                             "per-sample box)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hil", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run one scenario with one controller",
                         description=RUN_DESCRIPTION)
    run.add_argument("--scenario", required=True, metavar="NAME_OR_FILE",
                     help="packaged scenario name (python -m hil list) or TOML file")
    run.add_argument("--controller", choices=("robust", "conventional"), default="robust",
                     help="robust: the tube MPC; conventional: the same QP without tightening")
    _controller_arguments(run, "the config file's, else tubesteer",
                          "lockstep and real-time runs alike")
    run.add_argument("--out", required=True, metavar="DIR", help="output directory")
    run.add_argument("--duration", type=float, default=None, metavar="S",
                     help=f"override the scenario's duration [s] (0 < S <= {MAX_DURATION_S:g})")
    run.add_argument("--speed-kmh", type=float, default=None, metavar="V",
                     help="override the scenario's speed [km/h]: the initial speed and the "
                          "driver's set speed")
    run.add_argument("--bus", default=None, metavar="SPEC",
                     help="the bus: with --realtime the one the processes share (socketcan:vcan0, "
                          "or udp_multicast in a network namespace); without it the lockstep "
                          "run's, every frame through it (default: a virtual bus of the run)")
    run.add_argument("--realtime", action="store_true",
                     help="run the plant and the controller as separate real-time processes")
    run.add_argument("--shadow", action="store_true",
                     help="shadow mode: the emulated driver steers along the path and never "
                          "engages; the controller runs its law in SHADOW, never enabled, and "
                          "the report compares its plan with the driver's steering")
    run.add_argument("--external-controller", action="store_true",
                     help="start only the plant and the recorder; the controller runs elsewhere")
    run.set_defaults(func=cmd_run)
    paper = sub.add_parser("paper", help="the paper's matrix, with report.md and figures",
                           description=PAPER_DESCRIPTION)
    paper.add_argument("--out", default="out/paper", metavar="DIR",
                       help="output directory (default: out/paper)")
    _controller_arguments(paper, "both; with --config, the file's profile only ([mpc] profile, "
                                 "tubesteer if it names none)",
                          "every run of the matrix")
    paper.set_defaults(func=cmd_paper)
    faults = sub.add_parser("faults", help="the fault matrix: every fault of the catalogue, "
                            "judged against its expected reaction", description=FAULTS_DESCRIPTION)
    faults.add_argument("--out", default="out/faults", metavar="DIR",
                        help="output directory for faults.md and faults.json "
                             "(default: out/faults)")
    faults.add_argument("--catalogue", default=None, metavar="FILE.toml",
                        help="the fault catalogue (default: hil/fault_catalogue.toml)")
    faults.add_argument("--controller", choices=("robust", "conventional"), default="robust",
                        help="robust: the tube MPC; conventional: the same QP without tightening")
    faults.add_argument("--workers", type=int, default=None, metavar="N",
                        help="worker processes the cases run on (default: one per core)")
    _controller_arguments(faults, "the config file's, else tubesteer", "every case")
    faults.set_defaults(func=cmd_faults)
    lst = sub.add_parser("list", help="list the packaged scenarios", description=LIST_DESCRIPTION)
    lst.set_defaults(func=cmd_list)
    rec = sub.add_parser("recover", help="rewrite a recording cut short as a complete MCAP file",
                         description=RECOVER_DESCRIPTION)
    rec.add_argument("input", metavar="IN", help="the recording to recover (.mcap)")
    rec.add_argument("output", metavar="OUT",
                     help="the file to write (replaced if it exists; never IN)")
    rec.set_defaults(func=cmd_recover)
    camp = sub.add_parser("campaign", help="a Monte-Carlo or sweep study on Dask, with "
                          "results.parquet and report.md", description=campaign.DESCRIPTION)
    campaign.add_arguments(camp)
    camp.set_defaults(func=campaign.main)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (UsageError, ScenarioError, ParamsError, EmptySetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:  # a node process of a real-time run failed
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
