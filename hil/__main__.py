"""``python -m hil``: run, record and judge experiments.

    python -m hil run --scenario NAME_OR_FILE --controller robust|conventional
                      [--tube paper|rigorous] --out DIR
    python -m hil paper --out DIR        the paper's matrix: six scenarios x two controllers
    python -m hil list                   the packaged scenarios
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from controller.law.mpc_config import PROFILES
from controller.law.tube import EmptySetError
from controller.node.params import ParamsError
from hil.harness import RunData, RunSpec, run_lockstep
from hil.plots import paper_figures, run_figure
from hil.realtime import run_processes
from hil.report import A_Y_LIMIT_MPS2, run_metrics, write_json
from hil.scenario import PAPER_MATRIX, ScenarioError, available, load_scenario


def _run_one(scenario_name: str, spec: RunSpec, out: Path, bus: str | None = None,
             external_controller: bool = False,
             duration_s: float | None = None) -> tuple[RunData, dict]:
    scenario = load_scenario(scenario_name)
    if duration_s is not None:
        scenario = replace(scenario, duration_s=duration_s)
    if bus is None:
        data = run_lockstep(scenario, spec, out)
    else:
        data = run_processes(scenario, spec, out, bus, external_controller=external_controller)
    metrics = run_metrics(data)
    write_json(metrics, out / "report.json")
    run_figure(data, out)
    return data, metrics


def cmd_run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    spec = RunSpec(args.controller, args.tube, args.disturbance, args.profile)
    t0 = time.perf_counter()
    if (args.bus is None) != (not args.realtime):
        print("error: --realtime needs --bus SPEC (a bus that separate processes share: "
              "socketcan:vcan0, or udp_multicast in a network namespace), and --bus needs "
              "--realtime", file=sys.stderr)
        return 2
    if args.external_controller and not args.realtime:
        print("error: --external-controller needs --bus SPEC --realtime", file=sys.stderr)
        return 2
    _, m = _run_one(args.scenario, spec, out, args.bus, args.external_controller, args.duration)
    print(f"{m['scenario']} / {m['controller']}: max|e_y| {m['max_abs_e_y_m']:.3f} m, "
          f"max|a_y| {m['max_abs_a_y_mps2']:.2f} m/s^2 ({m['time_above_0p4g_s']:.2f} s above "
          f"0.4 g), max|delta| {m['max_abs_command_deg']:.2f} deg, max|rate| "
          f"{m['max_abs_command_rate_degps']:.2f} deg/s  [{time.perf_counter() - t0:.1f} s]")
    print(f"wrote {out / 'traffic.mcap'}, {out / 'report.json'}, {out / 'run.png'}")
    return 0


def _progress(i: int, n: int, label: str, t0: float) -> None:
    width = 30
    done = int(width * i / n)
    sys.stderr.write(f"\r[{'#' * done}{'.' * (width - done)}] {i}/{n} "
                     f"{time.perf_counter() - t0:5.1f} s  {label:<48}")
    sys.stderr.flush()


def cmd_paper(args: argparse.Namespace) -> int:
    out = Path(args.out)
    specs = [RunSpec("robust", args.tube, args.disturbance, args.profile),
             RunSpec("conventional", disturbance=args.disturbance, profile=args.profile)]
    jobs = [(s, spec) for s in PAPER_MATRIX for spec in specs]
    runs: list[RunData] = []
    metrics: list[dict] = []
    t0 = time.perf_counter()
    for i, (name, spec) in enumerate(jobs):
        _progress(i, len(jobs), f"{name} {spec.label}", t0)
        data, m = _run_one(name, spec, out / name / spec.label)
        runs.append(data)
        metrics.append(m)
    _progress(len(jobs), len(jobs), "figures", t0)
    figures = paper_figures(runs, out / "figures")
    elapsed = time.perf_counter() - t0
    sys.stderr.write("\n")
    (out / "summary.json").write_text(json.dumps(metrics, indent=2, default=str) + "\n")
    report = paper_report(metrics, figures, out, elapsed)
    (out / "report.md").write_text(report)
    print(f"{len(jobs)} runs in {elapsed:.1f} s; report: {out / 'report.md'}")
    return 0


def _fmt(v: object, digits: int = 3) -> str:
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


ROWS = (
    ("max |e_y| [m]", "max_abs_e_y_m", 3),
    ("RMS e_y [m]", "rms_e_y_m", 3),
    ("max |e_psi| [deg]", "max_abs_e_psi_deg", 2),
    ("max |a_y| [m/s^2]", "max_abs_a_y_mps2", 2),
    ("time |a_y| > 0.4 g [s]", "time_above_0p4g_s", 2),
    ("max |delta| cmd [deg]", "max_abs_command_deg", 2),
    ("max |d delta/dt| cmd [deg/s]", "max_abs_command_rate_degps", 2),
    ("fallbacks", "fallbacks", 0),
    ("solve time p50 [ms]", None, 3),
    ("solve time p99 [ms]", None, 3),
    ("bus load [%]", "bus_load_percent", 1),
)


def paper_report(metrics: list[dict], figures: list[Path], out: Path, elapsed_s: float) -> str:
    by = {(m["scenario"], m["controller"].split("-")[0]): m for m in metrics}
    lines = ["# The paper's experiments, measured", "",
             f"Six scenarios x two controllers, lockstep on the virtual CAN bus, {elapsed_s:.0f} s "
             "in all. Every number below is computed from the recording (command frames) and "
             "the plant's ground truth; rerun with `python -m hil paper --out DIR`.", ""]
    for name in PAPER_MATRIX:
        r, c = by[(name, "robust")], by[(name, "conventional")]
        lines += [f"## {name}", "",
                  f"speed {r['speed_mps']:.1f} m/s, mu {r['friction']}, true mass "
                  f"{r['mass_kg']:.0f} kg, bank tan {r['bank_tan']}; the reference itself "
                  f"demands {r['reference_peak_lat_accel_mps2']:.2f} m/s^2 "
                  f"({r['reference_peak_lat_accel_g']:.2f} g).", "",
                  f"| metric | {r['controller']} | {c['controller']} |", "|---|---|---|"]
        for label, key, digits in ROWS:
            if key is None:
                q = "p50" if "p50" in label else "p99"
                vals = [1e3 * m["wall_time_s"][q] for m in (r, c)]
            else:
                vals = [m[key] for m in (r, c)]
            cell = label.replace("|", "\\|")  # a bare | would end the Markdown cell
            lines.append(f"| {cell} | {_fmt(vals[0], digits)} | {_fmt(vals[1], digits)} |")
        lines.append("")
        for m in (r, c):
            act = m["constraint_active_fraction"]
            active = ", ".join(f"{k} {100 * v:.0f} %" for k, v in act.items() if v > 0)
            lines.append(f"{m['controller']}: share of cycles with a constraint active: "
                         f"{active or 'none'}.  ")
        lines.append("")
    lines += ["## The paper's claims", "", *claims(by), "", "## Figures", ""]
    lines += [f"![{p.stem}]({p.relative_to(out)})" for p in figures]
    return "\n".join(lines) + "\n"


def claims(by: dict) -> list[str]:
    out = []
    for name in PAPER_MATRIX[:3]:
        r, c = by[(name, "robust")], by[(name, "conventional")]
        held = r["max_abs_e_y_m"] < c["max_abs_e_y_m"]
        out.append(f"- {name}: robust MPC has the smaller lateral error: "
                   f"{'HELD' if held else 'NOT HELD'} (max |e_y| {r['max_abs_e_y_m']:.3f} m vs "
                   f"{c['max_abs_e_y_m']:.3f} m).")
    over = [(n, by[(n, "robust")]["time_above_0p4g_s"]) for n in PAPER_MATRIX]
    held = all(t == 0.0 for _, t in over)
    out.append(f"- Robust MPC keeps |a_y| under 0.4 g ({A_Y_LIMIT_MPS2:.2f} m/s^2): "
               f"{'HELD' if held else 'NOT HELD'} (time above: "
               + ", ".join(f"{n} {t:.2f} s" for n, t in over) + ").")
    r, c = by[("paper_80kph_mu06_light", "robust")], by[("paper_80kph_mu06_light", "conventional")]
    smaller = c["max_abs_e_y_m"] < r["max_abs_e_y_m"]
    over_c = c["time_above_0p4g_s"]
    out.append(f"- 80 km/h, light car: conventional MPC has the smaller lateral error: "
               f"{'HELD' if smaller else 'NOT HELD'} ({c['max_abs_e_y_m']:.3f} m vs "
               f"{r['max_abs_e_y_m']:.3f} m); and its |a_y| exceeds 0.4 g for about 2 s: "
               f"{'HELD' if 1.0 <= over_c <= 3.0 else 'NOT HELD'} ({over_c:.2f} s above).")
    return out


def cmd_list(_: argparse.Namespace) -> int:
    for name in available():
        s = load_scenario(name)
        print(f"{name:<34} {s.group:<7} {s.description}")
    return 0


def _disturbance_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--disturbance", choices=("per_sample", "continuous"), default=None,
                        help="how Table 1's W is read: a box per 20 ms sample (default for the "
                             "paper tube) or a bound on the continuous w(t) (default for the "
                             "rigorous tube, which has no tube for the per-sample box)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m hil", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run one scenario with one controller")
    run.add_argument("--scenario", required=True, help="packaged scenario name or TOML file")
    run.add_argument("--controller", choices=("robust", "conventional"), default="robust",
                     help="robust: the tube MPC; conventional: the same QP without tightening")
    run.add_argument("--profile", choices=PROFILES, default="tubesteer",
                     help="tubesteer (default): the actuator- and road-aware MPC; paper: "
                          "SAE 2019-01-0693 as published")
    run.add_argument("--tube", choices=("probabilistic", "paper", "rigorous"), default=None,
                     help="the robust controller's tube (default: the profile's: "
                          "probabilistic for tubesteer, the paper's Z_N for paper)")
    run.add_argument("--out", required=True, help="output directory")
    _disturbance_argument(run)
    run.add_argument("--duration", type=float, default=None,
                     help="override the scenario's duration [s]")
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
    paper.add_argument("--profile", choices=PROFILES, default="tubesteer")
    paper.add_argument("--tube", choices=("probabilistic", "paper", "rigorous"), default=None)
    _disturbance_argument(paper)
    paper.set_defaults(func=cmd_paper)
    lst = sub.add_parser("list", help="list the packaged scenarios")
    lst.set_defaults(func=cmd_list)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ScenarioError, ParamsError, EmptySetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:  # a node process of a real-time run failed
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
