"""The tubesteer controller on paths recorded by driving them: points that scatter about the road
by centimetres, at the spacing a recording gives (``python -m tools.recorded_path_study``). Not
a test.

Each road is a winding one of clothoids and arcs (transitions of 1-3 s, arcs of 0.5-3 s at the
speed, each asking up to 3 m/s^2 either way, seed 1) on mu 0.9, sampled at a spacing and given
a Gaussian scatter across both axes, written as a path file and driven in lockstep by the
robust controller (default plant and sensors, sensor seed 3): once with the curvature fit
chosen from the points (the default, :mod:`controller.law.path_scatter`) and once with the
fixed half-width of 2 m. Prints a markdown table of max abs e_y from 2 s on (the car starts on
the path's first point, along its fitted heading, and the first 2 s are its recovery from that
heading's error) and of the share of command frames at the rate limit, and writes the rows as
JSON. e_y is measured against the recorded path, so a scatter of s puts about 3 s into its
maximum by itself.
"""

from __future__ import annotations

import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from controller.law.path import CURVATURE_HALF_WINDOW_M, ReferencePath
from hil.harness import RunSpec, run_lockstep
from hil.report import run_metrics, truth_arrays
from hil.scenario import load_scenario
from tools.study_cli import check_workers, run_parallel, study_parser, write_rows

SPEEDS_KMH = (50.0, 90.0, 130.0)
#: (spacing [m], scatter [m]): clean, an RTK track at 50 Hz and 90 km/h, a worse one, at 10 Hz,
#: one recorded at 50 Hz while creeping (or a dense map), one at 10 Hz with a 2 cm receiver, a
#: sparse clean map
RECORDINGS = ((0.5, 0.0), (0.5, 0.01), (0.5, 0.03), (2.0, 0.03), (0.1, 0.02), (2.5, 0.02),
              (5.0, 0.0))
FITS = {"chosen": None, "fixed 2 m": CURVATURE_HALF_WINDOW_M}
LATERAL_ACCELERATION_MPS2 = 3.0
JUDGED_FROM_S = 2.0
_FINE_M = 0.05  # the road's own sampling, before it is recorded


def road(speed_mps: float, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """x, y [m] of the winding road of the module docstring at ``speed_mps``, every 5 cm."""
    rng = np.random.default_rng(seed)
    length = 25.0 * speed_mps
    k_max = LATERAL_ACCELERATION_MPS2 / speed_mps**2
    knots_s, knots_k = [0.0, 40.0], [0.0, 0.0]
    while knots_s[-1] < length - 60.0:
        ramp = rng.uniform(1.0, 3.0) * speed_mps
        hold = rng.uniform(0.5, 3.0) * speed_mps
        k = rng.uniform(-1.0, 1.0) * k_max
        knots_s += [knots_s[-1] + ramp, knots_s[-1] + ramp + hold]
        knots_k += [k, k]
    knots_s += [knots_s[-1] + 2.0 * speed_mps, length + 100.0]
    knots_k += [0.0, 0.0]
    s = np.arange(0.0, length, _FINE_M)
    kappa = np.interp(s, knots_s, knots_k)
    psi = np.concatenate(([0.0], np.cumsum(kappa[:-1]) * _FINE_M))
    x = np.concatenate(([0.0], np.cumsum(np.cos(psi[:-1])) * _FINE_M))
    y = np.concatenate(([0.0], np.cumsum(np.sin(psi[:-1])) * _FINE_M))
    return x, y


def recorded(speed_mps: float, spacing_m: float, scatter_m: float) -> tuple[np.ndarray, ...]:
    """The road at ``speed_mps`` sampled every ``spacing_m`` [m] with ``scatter_m`` [m] of
    Gaussian error on each axis (seed 7)."""
    x, y = road(speed_mps)
    keep = np.arange(0, x.size, round(spacing_m / _FINE_M))
    rng = np.random.default_rng(7)
    return (x[keep] + rng.normal(0.0, scatter_m, keep.size),
            y[keep] + rng.normal(0.0, scatter_m, keep.size))


def drive(speed_kmh: float, spacing_m: float, scatter_m: float, fit: str) -> dict:
    """One run of the study: the road at ``speed_kmh`` recorded every ``spacing_m`` [m] with
    ``scatter_m`` [m], the fit ``fit`` (a key of :data:`FITS`); its row of the JSON."""
    v = speed_kmh / 3.6
    x, y = recorded(v, spacing_m, scatter_m)
    with tempfile.TemporaryDirectory() as tmp:
        csv = Path(tmp) / "track.csv"
        points = "\n".join(f"{a:.4f},{b:.4f}" for a, b in zip(x, y, strict=True))
        csv.write_text(f"x_m,y_m\n{points}\n", encoding="utf-8")
        length = float(np.sum(np.hypot(np.diff(x), np.diff(y))))
        toml = Path(tmp) / "track.toml"
        toml.write_text(f'name = "recorded_{speed_kmh:.0f}kph"\ngroup = "check"\n'
                        f'description = "a recorded track"\nduration_s = '
                        f'{round((length - 30.0) / v, 1)}\n[path]\nkind = "csv"\n'
                        f'file = "{csv.name}"\n[road]\nfriction = 0.9\n[initial]\n'
                        f'speed_mps = {v}\n[driver]\nengage_at_s = 0.2\n[sensors]\nseed = 3\n',
                        encoding="utf-8")
        scenario = load_scenario(str(toml))
    if FITS[fit] is not None:  # the points as recorded (the file's), fitted as told
        scenario = replace(scenario, path=ReferencePath.from_points(
            np.round(x, 4), np.round(y, 4), curvature_half_window_m=FITS[fit]))
    data = run_lockstep(scenario, RunSpec())
    truth = truth_arrays(data)
    t, e_y = truth["time_s"], truth["e_y_m"]
    judged = (t >= JUDGED_FROM_S) & (t <= t[-1] - 3.0) & np.isfinite(e_y)
    m = run_metrics(data)
    return {"speed_kmh": speed_kmh, "spacing_m": spacing_m, "scatter_m": scatter_m, "fit": fit,
            "half_window_m": scenario.path.curvature_half_window_m,
            "read_scatter_m": scenario.path.point_scatter_m,
            "max_abs_e_y_m": float(np.max(np.abs(e_y[judged]))),
            "rms_e_y_m": float(np.sqrt(np.mean(e_y[judged] ** 2))),
            "judged_max_abs_e_y_m": m["max_abs_e_y_m"],
            "rate_limited_fraction": m["rate_limited_fraction"]}


def study(workers: int) -> list[dict]:
    """Every speed, recording and fit of the module docstring, on ``workers`` processes."""
    return run_parallel(drive, [(v, spacing, scatter, fit) for v in SPEEDS_KMH
                                for spacing, scatter in RECORDINGS for fit in FITS], workers)


def table(rows: list[dict]) -> str:
    head = " | ".join(f"{v:.0f} km/h" for v in SPEEDS_KMH)
    lines = [f"| spacing, scatter | fit half-width [m] | max abs e_y [m] (frames at the rate "
             f"limit), the fit chosen / fixed at 2 m: {head} |",
             "|---|---|" + "---|" * len(SPEEDS_KMH)]
    at = {(r["speed_kmh"], r["spacing_m"], r["scatter_m"], r["fit"]): r for r in rows}
    for spacing, scatter in RECORDINGS:
        cells, widths = [], []
        for v in SPEEDS_KMH:
            on, off = at[v, spacing, scatter, "chosen"], at[v, spacing, scatter, "fixed 2 m"]
            widths.append(f"{on['half_window_m']:.1f}")
            cells.append(f"{on['max_abs_e_y_m']:.3f} ({on['rate_limited_fraction']:.0%}) / "
                         f"{off['max_abs_e_y_m']:.3f} ({off['rate_limited_fraction']:.0%})")
        lines.append(f"| {spacing:g} m, {scatter * 100:g} cm | {' / '.join(widths)} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = study_parser("python -m tools.recorded_path_study", __doc__,
                          "out/recorded_path_study.json")
    args = parser.parse_args(argv)
    check_workers(parser, args)
    return write_rows(study(args.workers), args.output, table)


if __name__ == "__main__":
    raise SystemExit(main())
