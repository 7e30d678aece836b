"""``python -m hil``: run, record and judge experiments.

    python -m hil run --scenario NAME_OR_FILE --controller robust|conventional
                      [--profile tubesteer|paper] [--tube KIND] [--config FILE.toml]
                      [--speed-kmh V] --out DIR
    python -m hil paper --out DIR        the paper's matrix: six scenarios x both profiles x
                                         robust and conventional (--profile restricts it)
    python -m hil list                   the packaged scenarios
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import tomllib
from dataclasses import replace
from pathlib import Path

from controller.law.mpc_config import PROFILES
from controller.law.tube import EmptySetError
from controller.node.params import ControllerParams, ParamsError
from controller.node.run import load_config
from hil.harness import PROFILE_TUBES, RunData, RunSpec, run_lockstep
from hil.paper import paper_report
from hil.plots import paper_figures, run_figure
from hil.realtime import run_processes
from hil.report import run_metrics, write_json
from hil.scenario import PAPER_MATRIX, ScenarioError, available, load_scenario, with_speed


class UsageError(ValueError):
    """A command-line value that cannot be used; the message names the argument."""


def _run_one(scenario_name: str, spec: RunSpec, out: Path, bus: str | None = None,
             external_controller: bool = False, duration_s: float | None = None,
             setup: ControllerParams | None = None,
             speed_mps: float | None = None) -> tuple[RunData, dict]:
    scenario = load_scenario(scenario_name)
    if speed_mps is not None:
        scenario = with_speed(scenario, speed_mps)
    if duration_s is not None:
        scenario = replace(scenario, duration_s=duration_s)
    if bus is None:
        data = run_lockstep(scenario, spec, out, setup=setup)
    else:
        data = run_processes(scenario, spec, out, bus, setup=setup,
                             external_controller=external_controller)
    metrics = run_metrics(data)
    write_json(metrics, out / "report.json")
    run_figure(data, out)
    return data, metrics


def _file_profile(config: str | None) -> str | None:
    """The ``[mpc] profile`` a config file names itself, if it does."""
    if config is None:
        return None
    try:
        doc = tomllib.loads(Path(config).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None  # load_config says what is wrong with it
    mpc = doc.get("mpc")
    profile = mpc.get("profile") if isinstance(mpc, dict) else None
    return profile if isinstance(profile, str) else None


def _setup(config: str | None, profile: str) -> ControllerParams | None:
    """The config file laid over ``profile``'s defaults (None without a file)."""
    if config is None:
        return None
    try:
        return load_config(config, profile)
    except ParamsError as exc:
        raise UsageError(f"--config: {exc}") from None


def _spec(controller: str, args: argparse.Namespace, profile: str) -> RunSpec:
    tube = args.tube if controller == "robust" else None
    if tube is not None and tube not in PROFILE_TUBES[profile]:
        raise UsageError(f"--tube {tube}: not a tube of the {profile} profile (one of "
                         f"{', '.join(PROFILE_TUBES[profile])})")
    try:
        return RunSpec(controller, tube, args.disturbance, profile)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def cmd_run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    t0 = time.perf_counter()
    if (args.bus is None) != (not args.realtime):
        print("error: --realtime needs --bus SPEC (a bus that separate processes share: "
              "socketcan:vcan0, or udp_multicast in a network namespace), and --bus needs "
              "--realtime", file=sys.stderr)
        return 2
    if args.external_controller and not args.realtime:
        print("error: --external-controller needs --bus SPEC --realtime", file=sys.stderr)
        return 2
    speed = None
    if args.speed_kmh is not None:
        if not math.isfinite(args.speed_kmh) or args.speed_kmh <= 0.0:
            raise UsageError(f"--speed-kmh {args.speed_kmh}: the speed must be finite and > 0")
        speed = args.speed_kmh / 3.6
    profile = args.profile or _file_profile(args.config) or "tubesteer"
    if profile not in PROFILES:
        raise UsageError(f"--config: mpc.profile: expected one of {', '.join(PROFILES)}, got "
                         f"{profile!r}")
    spec = _spec(args.controller, args, profile)
    setup = _setup(args.config, profile)
    _, m = _run_one(args.scenario, spec, out, args.bus, args.external_controller, args.duration,
                    setup, speed)
    print(f"{m['scenario']} / {m['label']}: max|e_y| {m['max_abs_e_y_m']:.3f} m, "
          f"max|a_y| {m['max_abs_a_y_mps2']:.2f} m/s^2 ({m['time_above_0p4g_s']:.2f} s above "
          f"0.4 g; the path's own {m['path_time_above_0p4g_s']:.2f} s), max|delta| "
          f"{m['max_abs_command_deg']:.2f} deg, max|rate| "
          f"{m['max_abs_command_rate_degps']:.2f} deg/s  [{time.perf_counter() - t0:.1f} s]")
    print(f"wrote {out / 'traffic.mcap'}, {out / 'report.json'}, {out / 'run.png'}")
    return 0


def _progress(i: int, n: int, label: str, t0: float) -> None:
    width = 30
    done = int(width * i / n)
    sys.stderr.write(f"\r[{'#' * done}{'.' * (width - done)}] {i}/{n} "
                     f"{time.perf_counter() - t0:5.1f} s  {label:<56}")
    sys.stderr.flush()


def paper_profiles(args: argparse.Namespace) -> tuple[str, ...]:
    """The profiles ``hil paper`` runs: ``--profile``'s, else the one the config file names,
    else both."""
    if args.profile:
        return (args.profile,)
    named = _file_profile(args.config)
    if named is not None:
        if named not in PROFILES:
            raise UsageError(f"--config: mpc.profile: expected one of {', '.join(PROFILES)}, "
                             f"got {named!r}")
        return (named,)
    return PROFILES


def cmd_paper(args: argparse.Namespace) -> int:
    out = Path(args.out)
    profiles = paper_profiles(args)
    plan = []
    for profile in profiles:
        setup = _setup(args.config, profile)
        plan += [(_spec(c, args, profile), setup) for c in ("robust", "conventional")]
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
    for profile in profiles:
        figures += paper_figures([r for r in runs if r.spec.profile == profile],
                                 out / "figures" / profile)
    elapsed = time.perf_counter() - t0
    sys.stderr.write("\n")
    (out / "summary.json").write_text(json.dumps(metrics, indent=2, default=str) + "\n")
    report = paper_report(metrics, figures, out, elapsed, profiles)
    (out / "report.md").write_text(report)
    print(f"{len(jobs)} runs in {elapsed:.1f} s; report: {out / 'report.md'}")
    return 0


def cmd_list(_: argparse.Namespace) -> int:
    for name in available():
        s = load_scenario(name)
        print(f"{name:<34} {s.group:<7} {s.description}")
    return 0


def _disturbance_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--disturbance", choices=("per_sample", "continuous"), default=None,
                        help="paper profile: how Table 1's W is read: a box per 20 ms sample "
                             "(default for the paper tube) or a bound on the continuous w(t) "
                             "(default for the rigorous tube, which has no tube for the "
                             "per-sample box)")


def _controller_arguments(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--profile", choices=PROFILES, default=None,
                        help=f"tubesteer: the actuator- and road-aware MPC; paper: SAE "
                             f"2019-01-0693 as published (default: {what})")
    parser.add_argument("--tube", choices=("probabilistic", "paper", "rigorous"), default=None,
                        help="the robust controller's tube (default: the profile's: "
                             "probabilistic for tubesteer, the paper's Z_N for paper)")
    parser.add_argument("--config", default=None, metavar="FILE.toml",
                        help="controller configuration (controller/node/params.py), laid over "
                             "the profile's defaults; lockstep and real-time runs alike")
    _disturbance_argument(parser)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hil", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run one scenario with one controller")
    run.add_argument("--scenario", required=True, help="packaged scenario name or TOML file")
    run.add_argument("--controller", choices=("robust", "conventional"), default="robust",
                     help="robust: the tube MPC; conventional: the same QP without tightening")
    _controller_arguments(run, "the config file's, else tubesteer")
    run.add_argument("--out", required=True, help="output directory")
    run.add_argument("--duration", type=float, default=None,
                     help="override the scenario's duration [s]")
    run.add_argument("--speed-kmh", type=float, default=None, metavar="V",
                     help="override the scenario's speed [km/h]: the initial speed and the "
                          "driver's set speed")
    run.add_argument("--bus", default=None,
                     help="with --realtime: the shared bus, e.g. socketcan:vcan0 or "
                          "udp_multicast (default: lockstep in this process on a virtual bus)")
    run.add_argument("--realtime", action="store_true",
                     help="run the plant and the controller as separate real-time processes")
    run.add_argument("--external-controller", action="store_true",
                     help="start only the plant and the recorder; the controller runs elsewhere")
    run.set_defaults(func=cmd_run)
    paper = sub.add_parser("paper", help="the paper's matrix, with report.md and figures")
    paper.add_argument("--out", default="out/paper", help="output directory")
    _controller_arguments(paper, "both; a config file that names one restricts it to that one")
    paper.set_defaults(func=cmd_paper)
    lst = sub.add_parser("list", help="list the packaged scenarios")
    lst.set_defaults(func=cmd_list)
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
