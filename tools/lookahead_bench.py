"""Solver benchmark of the tubesteer MPC in closed loop (``python -m tools.lookahead_bench``;
``make bench``). Not a test.

Each of the paper's six scenarios runs in lockstep on the emulated car (the harness's
``run_lockstep``: bus frames, Kalman filter, dead-time compensation, the QP, the limiter) with the
tubesteer profile's robust controller, once per solver. Per ACTIVE cycle we take the QP's update +
solve wall time (:attr:`MpcResult.wall_time_s`, what the node pays), the solver's own solve
time and its iterations, and report their percentiles per solver over all six runs, with the
fallbacks and the largest command difference between the solvers on the same cycle of the
same run (the runs diverge once a command differs by a quantum, so the difference is taken up
to the first diverging command only).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from controller.node.params import profile_defaults
from hil.harness import RunSpec, run_lockstep
from hil.scenario import PAPER_MATRIX, load_scenario
from tools.qp_bench import machine

SOLVERS = ("daqp", "osqp")


def _percentiles(values: list[float], scale: float = 1.0) -> dict[str, float]:
    a = np.asarray(values, dtype=float) * scale
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


def run_bench(scenarios: tuple[str, ...] = PAPER_MATRIX) -> dict:
    """Every scenario with every solver; the rows of the report."""
    base = profile_defaults("tubesteer")
    rows = []
    commands: dict[str, dict[str, list[float]]] = {s: {} for s in SOLVERS}
    for solver in SOLVERS:
        setup = replace(base, lookahead=replace(base.lookahead, solver=solver))
        wall, solve, iterations, fallbacks = [], [], [], 0
        for name in scenarios:
            data = run_lockstep(load_scenario(name), RunSpec(), setup=setup)
            cycles = [c for c in data.cycles if c.mpc is not None]
            commands[solver][name] = [c.command.angle_rad for c in data.cycles]
            for c in cycles:
                fallbacks += int(c.mpc.fallback)
                wall.append(c.mpc.wall_time_s)
                solve.append(c.mpc.solve_time_s)
                iterations.append(c.mpc.iterations)
        rows.append({"solver": solver, "cycles": len(wall), "fallbacks": fallbacks,
                     "wall_time_us": _percentiles(wall, 1e6),
                     "solve_time_us": _percentiles(solve, 1e6),
                     "iterations": _percentiles(iterations)})
    diff = 0.0
    for name in scenarios:
        a, b = commands["daqp"][name], commands["osqp"][name]
        for x, y in zip(a, b, strict=False):
            if x != y:
                diff = max(diff, abs(x - y))
                break
    horizon = base.lookahead.horizon
    return {"machine": machine(), "horizon": horizon, "scenarios": list(scenarios),
            "first_command_difference_rad": diff, "rows": rows}


def table(report: dict) -> str:
    lines = [f"tubesteer QP, N = {report['horizon']}, closed loop over "
             f"{len(report['scenarios'])} scenarios",
             "| solver | cycles | fallbacks | wall p50 / p99 / max [us] | solve p50 / p99 [us] "
             "| iterations p50 / p99 |", "|---|---|---|---|---|---|"]
    for r in report["rows"]:
        w, s, it = r["wall_time_us"], r["solve_time_us"], r["iterations"]
        lines.append(f"| {r['solver']} | {r['cycles']} | {r['fallbacks']} | {w['p50']:.0f} / "
                     f"{w['p99']:.0f} / {w['max']:.0f} | {s['p50']:.0f} / {s['p99']:.0f} | "
                     f"{it['p50']:.0f} / {it['p99']:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.lookahead_bench",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--output", default="bench/lookahead.json", metavar="FILE.json",
                        help="where to write the results (default: %(default)s)")
    args = parser.parse_args(argv)
    report = run_bench()
    Path(args.output).write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    print(table(report))
    print(f"wrote {args.output}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
