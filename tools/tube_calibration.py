"""The probabilistic tube's a_y margin against what the plan misses:
``python -m tools.tube_calibration``. Not a test.

    python -m tools.tube_calibration [SCENARIO ...] [--config FILE.toml] [--output FILE.json]

Runs each scenario (default: the flat-road lane changes and curves of :data:`SCENARIOS`) in
lockstep with the tubesteer robust controller and, at every solve, keeps the plan's lateral
acceleration at each constrained stage k and the tube's margin there. Stage k of a plan made at
t is where the car is at t + theta + k T (theta the dead time the law uses at that cycle, T the
sample time), so the plan's miss at stage k is the car's true a_y then less the plan's. The
table: per stage, the miss's p50 / p99 / max and standard deviation, the margin's p50, and the
coverage, the fraction of plans whose miss at that stage is within the margin (the tube
promises its quantile, 0.99 by default). Flat roads only: on a bank the plan's a_y carries the
bank's gravity, which the car's accelerometer does not feel.
"""

from __future__ import annotations

import functools
import sys

import numpy as np

from controller.law.lookahead_mpc import LookaheadMpc
from tools.study_cli import study_parser, write_rows

#: flat roads: the paper's lane changes on mu 0.4 and 0.6, the ISO 3888-1 course, a winding road
SCENARIOS = ("paper_60kph_mu04_nominal", "paper_80kph_mu06_nominal", "paper_80kph_mu06_light",
             "iso3888_1_60kph_mu1", "winding_road_80kph_mu09")


class PlanRecorder:
    """Wraps :meth:`LookaheadMpc.solve` while installed: each solve's plan a_y [m/s^2] and
    margin at the constrained stages, in the order of the solves."""

    def __init__(self) -> None:
        self.solves: list[tuple[np.ndarray, np.ndarray, np.ndarray] | None] = []
        self._original = LookaheadMpc.solve

    def __enter__(self) -> PlanRecorder:
        original = self._original

        @functools.wraps(original)
        def solve(mpc: LookaheadMpc, z0, yaw_rates, disturbances, last_command, speed,
                  *args, **kwargs):
            result = original(mpc, z0, yaw_rates, disturbances, last_command, speed,
                              *args, **kwargs)
            self.solves.append(plan_lateral_acceleration(mpc, result, z0, yaw_rates,
                                                         disturbances, last_command, speed,
                                                         *args, **kwargs))
            return result

        LookaheadMpc.solve = solve  # type: ignore[method-assign]
        return self

    def __exit__(self, *exc: object) -> None:
        LookaheadMpc.solve = self._original  # type: ignore[method-assign]


def plan_lateral_acceleration(mpc: LookaheadMpc, result, z0, yaw_rates, disturbances,
                              last_command, speed, *args, **kwargs
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(constrained stages, the plan's a_y there, the tube's margin there), None for a
    fallback."""
    if result.fallback:
        return None
    d = mpc.design_at(speed)
    N = mpc.config.horizon
    r = np.asarray(yaw_rates, dtype=float)
    dist = np.broadcast_to(np.asarray(disturbances, dtype=float), (N + 1,))
    yaw = args[3] if len(args) > 3 else kwargs.get("yaw_disturbances_radps2", 0.0)
    yaw = np.broadcast_to(np.asarray(yaw, dtype=float), (N + 1,))
    p = np.concatenate((z0, r, dist, yaw, [last_command, 1.0]))
    v = result.nominal_inputs[d.blocks.argmax(axis=0)]
    states = (d.Su @ v + d.Zp @ p).reshape(N, -1)
    ay = states @ d.model.Ca + d.model.ca_r * r[1:] + dist[1:]
    covariance = args[0] if args else kwargs.get("error_covariance")
    margin = mpc.lateral_acceleration_margin(d, covariance)
    stages = d.ay_stages
    return stages, ay[stages - 1], margin[stages - 1]


def misses(scenario: str, config: str | None) -> dict[int, list[tuple[float, float]]]:
    """Per constrained stage, (miss, margin) of every plan of one robust run [m/s^2]."""
    from controller.node.params import profile_defaults
    from controller.node.run import load_config
    from hil.harness import RunSpec, run_lockstep, truth_arrays
    from hil.scenario import load_scenario

    setup = profile_defaults("tubesteer") if config is None else load_config(config, "tubesteer")
    T = setup.lookahead.sample_time_s
    with PlanRecorder() as recorder:
        res = run_lockstep(load_scenario(scenario), RunSpec(controller="robust"), setup=setup)
    cycles = [c for c in res.cycles if c.mpc is not None]
    if len(cycles) != len(recorder.solves):
        raise RuntimeError(f"{scenario}: {len(cycles)} cycles with a plan, "
                           f"{len(recorder.solves)} solves")
    tr = truth_arrays(res)
    t_end = tr["time_s"][-1]
    out: dict[int, list[tuple[float, float]]] = {}
    for c, solve in zip(cycles, recorder.solves, strict=True):
        if solve is None:
            continue
        theta = c.dead_time_s if np.isfinite(c.dead_time_s) else setup.actuator.dead_time_s
        for k, ay, margin in zip(*solve, strict=True):
            t = c.time_s + theta + int(k) * T
            if t <= t_end:
                actual = float(np.interp(t, tr["time_s"], tr["lat_accel_mps2"]))
                out.setdefault(int(k), []).append((actual - float(ay), float(margin)))
    return out


def table_rows(name: str, by_stage: dict[int, list[tuple[float, float]]],
               horizon: int) -> list[dict]:
    stages = sorted(by_stage)
    shown = sorted({stages[0], 10, 20, 40, horizon} & set(stages))
    rows = []
    for k in shown:
        miss, margin = np.array(by_stage[k]).T
        a = np.abs(miss)
        rows.append({"scenario": name, "stage": k, "plans": int(a.size),
                     "miss_p50_mps2": float(np.percentile(a, 50)),
                     "miss_p99_mps2": float(np.percentile(a, 99)),
                     "miss_max_mps2": float(a.max()), "miss_std_mps2": float(miss.std()),
                     "margin_p50_mps2": float(np.median(margin)),
                     "coverage": float(np.mean(a <= margin))})
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = study_parser("python -m tools.tube_calibration", __doc__,
                          "out/tube_calibration.json", workers=False)
    parser.add_argument("scenarios", nargs="*", metavar="SCENARIO",
                        help=f"packaged names or files (default: {', '.join(SCENARIOS)})")
    parser.add_argument("--config", metavar="FILE.toml",
                        help="controller configuration over the tubesteer defaults")
    args = parser.parse_args(argv)
    from controller.node.params import profile_defaults
    horizon = profile_defaults("tubesteer").lookahead.horizon
    pooled: dict[int, list[tuple[float, float]]] = {}
    rows: list[dict] = []
    for name in args.scenarios or SCENARIOS:
        by_stage = misses(name, args.config)
        rows += table_rows(name, by_stage, horizon)
        for k, values in by_stage.items():
            pooled.setdefault(k, []).extend(values)
    rows += table_rows("all", pooled, horizon)
    return write_rows(rows, args.output, table)


def table(rows: list[dict]) -> str:
    """The rows as a markdown table."""
    lines = ["| scenario | stage | plans | miss p50 / p99 / max [m/s^2] | miss std | margin p50 | "
             "coverage |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['scenario']} | {r['stage']} | {r['plans']} | {r['miss_p50_mps2']:.2f} / "
              f"{r['miss_p99_mps2']:.2f} / {r['miss_max_mps2']:.2f} | {r['miss_std_mps2']:.2f} | "
              f"{r['margin_p50_mps2']:.2f} | {r['coverage']:.3f} |" for r in rows]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
