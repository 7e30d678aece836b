"""Solver benchmark of the MPC (``python -m tools.qp_bench``; ``make bench``). Not a test.

Scenario: the linear error model at one speed (default 22.2 m/s) driven through a sinusoidal
road curvature (steady lateral acceleration amplitude 2 m/s^2, period 4 s) with w drawn uniformly
from W (scaled by ``--w-scale``) every 20 ms, closed through the controller with the default
solver (DAQP, exact; OSQP when DAQP is not among ``--solvers``) and the final limiter. The
measured error states, curvatures and last commands of that closed loop are recorded once per
horizon and tube kind, then replayed, cycle by cycle and in order, to every solver: each sees
the same sequence of QPs, warm-started from its own previous solution.

Per cycle we time update + solve (the wall time the node pays; :attr:`MpcResult.wall_time_s`),
record the solver's own solve time and iterations, and compare delta_feedback with a reference
solution of the same QP (Clarabel at tight tolerances through cvxpy) on a subset of cycles
(cycles that fell back, or that cvxpy failed, are counted and left out of the error).
The cvxpy variant is the same QP written the way a user would, with cvxpy Parameters (so the
problem is compiled once) and solved each cycle with OSQP through cvxpy, on fewer cycles.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass, replace
from importlib import metadata
from pathlib import Path

import numpy as np

from controller.law.disturbance import DisturbanceBox
from controller.law.limiter import SteeringLimits, limit
from controller.law.model import VehicleParams, discretise, error_model
from controller.law.mpc import TubeMpc
from controller.law.mpc_config import MpcConfig, TubeKind
from controller.law.mpc_design import SpeedPointDesign
from controller.law.tube import EmptySetError


class CvxpyMpc:
    """The QP of eq. 23 for one design written in cvxpy, as a user would (DPP Parameters).

    Built from the mathematics (SpeedPointDesign), not from the matrices of
    controller.law.qp_layout.QpLayout, so that it can serve as an independent oracle in the tests.
    ``solve`` takes the same per-cycle quantities as the layout and returns delta_feedback [rad]
    and the nominal plan.
    """

    def __init__(self, design: SpeedPointDesign, config: MpcConfig) -> None:
        import cvxpy as cp

        self.cp = cp
        self.design = design
        N = config.horizon
        b, w = config.bounds, config.weights
        Ad, Bd = design.discrete.Ad, design.discrete.Bd[:, 0]
        K = design.K[0]
        self.x = x = cp.Variable((N + 1, 4))
        self.u = u = cp.Variable(N)
        s = cp.Variable((N, 3), nonneg=True)
        s_term = cp.Variable(nonneg=True)
        s_rate = cp.Variable(nonneg=True)
        self.dx = cp.Parameter(4)
        self.road_ay = cp.Parameter()
        self.steering_ss = cp.Parameter()
        self.rate_centre = cp.Parameter()
        self.rate_half = cp.Parameter(nonneg=True)
        ebar, pbar = design.lateral_error_bar_m, design.heading_error_bar_rad
        abar, ubar = design.lateral_acceleration_bar_mps2, design.steering_bar_rad
        step = design.rate_step_rad
        cons = [x[i + 1] == Ad @ x[i] + Bd * u[i] for i in range(N)]
        cost = 0
        if design.tube is TubeKind.NONE:
            cons.append(x[0] == self.dx)
        else:
            G = design.tube_set.generators
            xi = cp.Variable(G.shape[1])
            cons += [x[0] + G @ xi == self.dx, xi <= 1.0, xi >= -1.0]
            cost += w.generator_weight * cp.sum_squares(xi)
        stage = np.block([[design.Q, design.S.reshape(-1, 1)],
                          [design.S.reshape(1, -1), np.array([[design.R]])]])
        stage = (stage + stage.T) / 2.0
        for i in range(N):
            cons += [cp.abs(x[i, 0]) <= ebar + b.lateral_error_max_m * s[i, 0],
                     cp.abs(x[i, 2]) <= pbar + b.heading_error_max_rad * s[i, 1]]
            a_dev = design.C @ x[i] + design.D * u[i]
            slack_ay = b.lateral_acceleration_max_mps2 * s[i, 2]
            cons += [a_dev <= abar - self.road_ay + slack_ay,
                     a_dev >= -abar - self.road_ay - slack_ay]
            cost += cp.quad_form(cp.hstack([x[i], u[i]]), cp.psd_wrap(stage))
        cons += [u <= ubar - self.steering_ss, u >= -ubar - self.steering_ss]
        if N > 1:
            cons.append(cp.abs(cp.diff(u)) <= design.rate_bar_rad)
        Hf, bf = design.terminal_set.H, design.terminal_set.b
        cons.append(Hf @ x[N] <= bf + bf * s_term)
        if design.tube is TubeKind.RIGOROUS:
            cons.append(cp.abs(K @ x[N] - u[N - 1]) <= design.rate_bar_rad + step * s_term)
        cons.append(cp.abs(u[0] - K @ x[0] - self.rate_centre) <= self.rate_half + step * s_rate)
        cost += cp.quad_form(x[N], cp.psd_wrap(design.P))
        slacks = cp.hstack([cp.vec(s, order="F"), s_term, s_rate])
        cost += w.slack_linear_weight * cp.sum(slacks)
        cost += w.slack_quadratic_weight * cp.sum_squares(slacks)
        self.problem = cp.Problem(cp.Minimize(cost), cons)

    def solve(self, dx_meas: np.ndarray, steering_ss_rad: float, road_lat_acc_mps2: float,
              last_command_rad: float, solver: str = "OSQP", feedforward_rad: float = 0.0,
              feedback_weight: float = 1.0, **solver_options: object
              ) -> tuple[float, np.ndarray, np.ndarray]:
        """(delta_feedback [rad], nominal states (N+1, 4), nominal inputs (N,))."""
        d = self.design
        self.dx.value = np.asarray(dx_meas, dtype=float)
        self.road_ay.value = road_lat_acc_mps2
        self.steering_ss.value = steering_ss_rad
        target = (last_command_rad - feedforward_rad) / feedback_weight
        self.rate_centre.value = target - steering_ss_rad - float(d.K[0] @ dx_meas)
        self.rate_half.value = d.rate_step_rad / feedback_weight
        self.problem.solve(solver=solver, **solver_options)
        if self.problem.status not in ("optimal", "optimal_inaccurate"):
            raise RuntimeError(f"cvxpy: {self.problem.status}")
        states, inputs = self.x.value, self.u.value
        delta = steering_ss_rad + float(d.K[0] @ (dx_meas - states[0])) + float(inputs[0])
        return delta, states, inputs


CLARABEL_TIGHT = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10,
                  "tol_ktratio": 1e-9}


@dataclass(frozen=True)
class Scenario:
    """The benchmark closed loop (see the module docstring)."""

    speed_mps: float = 22.2
    lateral_acceleration_amplitude_mps2: float = 2.0
    curvature_period_s: float = 4.0
    w_scale: float = 1.0
    seed: int = 1

    def curvature(self, k: int, sample_time_s: float) -> float:
        kappa0 = self.lateral_acceleration_amplitude_mps2 / self.speed_mps**2
        return kappa0 * math.sin(2.0 * math.pi * k * sample_time_s / self.curvature_period_s)


def record_closed_loop(mpc: TubeMpc, scenario: Scenario, cycles: int
                       ) -> list[tuple[np.ndarray, float, float]]:
    """Run the closed loop with ``mpc`` and return (error state, curvature, last command)."""
    disc = discretise(error_model(mpc.params, scenario.speed_mps), mpc.config.sample_time_s,
                      mpc.config.discretisation)
    w = np.asarray(mpc.disturbance.at_speed(mpc.params, scenario.speed_mps,
                                            mpc.config.sample_time_s).halfwidth)
    rng = np.random.default_rng(scenario.seed)
    limits = SteeringLimits(sample_time_s=mpc.config.sample_time_s)
    x = np.zeros(4)
    last = 0.0
    log = []
    for k in range(cycles):
        kappa = scenario.curvature(k, mpc.config.sample_time_s)
        log.append((x.copy(), kappa, last))
        result = mpc.solve(x, scenario.speed_mps, kappa, last)
        last = limit(result.delta_feedback_rad, last, limits).angle_rad
        x = (disc.Ad @ x + disc.Bd[:, 0] * last + disc.Ed[:, 0] * scenario.speed_mps * kappa
             + rng.uniform(-1.0, 1.0, 4) * w)
    return log


def _nanmax(values: np.ndarray) -> float | None:
    """The largest finite value (failed cycles are NaN), or None when there is none."""
    finite = values[np.isfinite(values)]
    return float(finite.max()) if finite.size else None


def _percentiles(values_s: list[float]) -> dict[str, float]:
    v = np.asarray(values_s) * 1e6
    return {"p50_us": float(np.percentile(v, 50)), "p99_us": float(np.percentile(v, 99)),
            "max_us": float(v.max())}


def replay(mpc: TubeMpc, log: list, speed_mps: float) -> dict[str, object]:
    """Solve the recorded cycles in order; timings, iterations and the delta_feedback values."""
    mpc.reset()
    mpc.prepare([speed_mps])
    wall, solve, iters, deltas, fallbacks = [], [], [], [], 0
    for x, kappa, last in log:
        r = mpc.solve(x, speed_mps, kappa, last)
        wall.append(r.wall_time_s)
        solve.append(r.solve_time_s)
        iters.append(r.iterations)
        # a fallback is not a solution of this QP: it is counted, not compared
        deltas.append(math.nan if r.fallback else r.delta_feedback_rad)
        fallbacks += int(r.fallback)
    return {"wall": wall, "solve": solve, "iterations": iters, "delta": deltas,
            "fallbacks": fallbacks}


def replay_cvxpy(cvx: CvxpyMpc, log: list, speed_mps: float, **options: object
                 ) -> dict[str, object]:
    """The recorded cycles through the cvxpy formulation: wall time of each solve call."""
    d = cvx.design
    wall, deltas, failures = [], [], 0
    for x, kappa, last in log:
        dx = np.array(x, dtype=float)
        steer_ss = d.steady_steering_per_curvature_rad_m * kappa
        dx[2] -= d.steady_heading_per_curvature_rad_m * kappa
        t0 = time.perf_counter()
        try:
            delta, _, _ = cvx.solve(dx, steer_ss, speed_mps**2 * kappa, last, **options)
        except RuntimeError:
            delta = math.nan
            failures += 1
        wall.append(time.perf_counter() - t0)
        deltas.append(delta)
    return {"wall": wall, "delta": deltas, "failures": failures}


def machine() -> dict[str, object]:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    versions = {}
    for pkg in ("osqp", "daqp", "cvxpy", "clarabel", "numpy", "scipy"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "platform": platform.platform(), "versions": versions}


def run_bench(horizons: list[int], kinds: list[TubeKind], cycles: int, cvxpy_cycles: int,
              reference_every: int, scenario: Scenario, solvers: list[str],
              progress: bool = True) -> dict[str, object]:
    """The whole benchmark as a JSON-able dict (see the module docstring)."""
    params = VehicleParams()
    W = DisturbanceBox(tuple(v * scenario.w_scale for v in DisturbanceBox().halfwidth))
    rows = []
    for N in horizons:
        for kind in kinds:
            base = replace(MpcConfig(), horizon=N, tube=kind)
            t0 = time.perf_counter()
            # the closed loop is recorded with the exact solver when there is one
            recorder = TubeMpc(params, W, replace(base, solver="daqp" if "daqp" in solvers
                                                  else "osqp"))
            try:
                recorder.prepare([scenario.speed_mps])
            except EmptySetError as exc:
                rows.append({"horizon": N, "tube": kind.value, "refused": str(exc)})
                if progress:
                    print(f"N={N} {kind.value}: refused: {exc}", file=sys.stderr, flush=True)
                continue
            build_s = time.perf_counter() - t0
            log = record_closed_loop(recorder, scenario, cycles)
            design = recorder.design(scenario.speed_mps)
            cvx = CvxpyMpc(design, base)
            ref_idx = list(range(0, cycles, reference_every))
            ref = replay_cvxpy(cvx, [log[i] for i in ref_idx], scenario.speed_mps,
                               solver="CLARABEL", **CLARABEL_TIGHT)["delta"]
            results = {}
            for solver in solvers:
                mpc = TubeMpc(params, W, replace(base, solver=solver))
                out = replay(mpc, log, scenario.speed_mps)
                err = np.abs(np.asarray(out["delta"])[ref_idx] - np.asarray(ref))
                results[solver] = {"wall": _percentiles(out["wall"]),
                                   "solver_time": _percentiles(out["solve"]),
                                   "iterations_p50": float(np.percentile(out["iterations"], 50)),
                                   "iterations_p99": float(np.percentile(out["iterations"], 99)),
                                   "fallbacks": out["fallbacks"], "cycles": len(log),
                                   "max_error_rad": _nanmax(err),
                                   "p99_error_rad": float(np.nanpercentile(err, 99))
                                   if np.any(np.isfinite(err)) else None}
            sub = log[:cvxpy_cycles]
            cv = replay_cvxpy(cvx, sub, scenario.speed_mps, solver="OSQP",
                              eps_abs=base.osqp.eps_abs, eps_rel=base.osqp.eps_rel,
                              polish=base.osqp.polishing, max_iter=base.osqp.max_iter)
            cerr = np.abs(np.asarray(cv["delta"])[[i for i in ref_idx if i < len(sub)]]
                          - np.asarray(ref)[:len([i for i in ref_idx if i < len(sub)])])
            results["cvxpy+osqp"] = {"wall": _percentiles(cv["wall"]), "cycles": len(sub),
                                     "failures": cv["failures"],
                                     "max_error_rad": _nanmax(cerr)}
            row = {"horizon": N, "tube": kind.value, "build_time_s": build_s,
                   "terminal_halfspaces": design.terminal_set.n_halfspaces,
                   "tube_generators": design.tube_set.n_generators,
                   "reference_cycles": len(ref_idx), "solvers": results,
                   "cvxpy_over_osqp_p50": results["cvxpy+osqp"]["wall"]["p50_us"]
                   / results["osqp"]["wall"]["p50_us"] if "osqp" in results else None}
            rows.append(row)
            if progress:
                print(_row_text(row), file=sys.stderr, flush=True)
    return {"scenario": scenario.__dict__, "w_box": list(W.halfwidth), "machine": machine(),
            "rows": rows}


def _row_text(row: dict) -> str:
    parts = [f"N={row['horizon']:<3d} {row['tube']:<5s}"]
    for name, r in row["solvers"].items():
        w = r["wall"]
        parts.append(f"{name} {w['p50_us']:.0f}/{w['p99_us']:.0f}/{w['max_us']:.0f}us")
    return "  ".join(parts)


def _int(value: float | None) -> str:
    return "" if value is None else f"{value:.0f}"


def table(report: dict) -> str:
    """The benchmark as a Markdown table (times in microseconds)."""
    head = ("| N | tube | solver | cycles | wall p50 | wall p99 | wall max | solver p50 | "
            "iter p50 | iter p99 | fallbacks (cvxpy: failures) | max err [rad] | "
            "cvxpy / this (p50) |")
    lines = [head, "|" + "---|" * 13]
    refused = []
    for row in report["rows"]:
        if "refused" in row:
            refused.append(f"N = {row['horizon']} {row['tube']}: {row['refused']}")
            continue
        cv = row["solvers"]["cvxpy+osqp"]["wall"]["p50_us"]
        for name, r in row["solvers"].items():
            w = r["wall"]
            st = r.get("solver_time", {}).get("p50_us")
            ratio = "" if name.startswith("cvxpy") else f"{cv / w['p50_us']:.0f}x"
            err = r.get("max_error_rad")
            lines.append(
                f"| {row['horizon']} | {row['tube']} | {name} | {r['cycles']} | "
                f"{w['p50_us']:.0f} | {w['p99_us']:.0f} | {w['max_us']:.0f} | "
                f"{'' if st is None else f'{st:.0f}'} | "
                f"{_int(r.get('iterations_p50'))} | {_int(r.get('iterations_p99'))} | "
                f"{r.get('fallbacks', r.get('failures', ''))} | "
                f"{'' if err is None else f'{err:.1e}'} | {ratio} |")
    m = report["machine"]
    lines += ["", *(f"Refused: {r}" for r in refused)]
    lines.append("")
    lines.append(f"Machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, "
                 + ", ".join(f"{k} {v}" for k, v in m["versions"].items() if v))
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true",
                   help="N = 4 and 16 only, 1000 cycles, 100 cvxpy cycles (about a minute)")
    p.add_argument("--cycles", type=int, default=10_000, help="closed-loop cycles per case")
    p.add_argument("--cvxpy-cycles", type=int, default=500, help="cycles solved through cvxpy")
    p.add_argument("--reference-every", type=int, default=50,
                   help="compare with the tight Clarabel solution every this many cycles")
    p.add_argument("--horizons", type=int, nargs="+", default=[4, 8, 16, 32, 64])
    p.add_argument("--solvers", nargs="+", default=["osqp", "daqp"], choices=["osqp", "daqp"])
    p.add_argument("--w-scale", type=float, default=1.0,
                   help="scale of the Table 1 W box for the closed loop and the design")
    p.add_argument("--speed", type=float, default=22.2, help="speed of the closed loop [m/s]")
    p.add_argument("--output", default="bench/controller.json", help="JSON result file")


def run(args: argparse.Namespace) -> int:
    horizons = [4, 16] if args.quick else args.horizons
    cycles = 1000 if args.quick else args.cycles
    cvxpy_cycles = 100 if args.quick else args.cvxpy_cycles
    for name, v in (("--cycles", cycles), ("--cvxpy-cycles", cvxpy_cycles),
                    ("--reference-every", args.reference_every)):
        if v < 1:
            print(f"error: {name} must be >= 1, got {v}", file=sys.stderr)
            return 2
    if not (math.isfinite(args.w_scale) and args.w_scale > 0 and math.isfinite(args.speed)
            and args.speed > 0):
        print("error: --w-scale and --speed must be finite and > 0", file=sys.stderr)
        return 2
    scenario = Scenario(speed_mps=args.speed, w_scale=args.w_scale)
    report = run_bench(horizons, [TubeKind.PAPER, TubeKind.NONE], cycles, cvxpy_cycles,
                       args.reference_every, scenario, args.solvers)
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    print(table(report))
    print(f"\nwritten {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.qp_bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
