"""The paper's matrix judged: ``report.md`` from the rows of ``summary.json``.

Each scenario has one row per profile and controller (robust, conventional); the paper's claims
(SAE 2019-01-0693, sections 4-5) are judged for each profile separately.
"""

from __future__ import annotations

from pathlib import Path

from hil.report import A_Y_LIMIT_MPS2
from hil.scenario import PAPER_MATRIX

CONTROLLERS = ("robust", "conventional")

#: (label, key path into a run's metrics, digits, scale of the value)
ROWS: tuple[tuple[str, tuple[str, ...], int, float], ...] = (
    ("max |e_y| [m]", ("max_abs_e_y_m",), 3, 1.0),
    ("RMS e_y [m]", ("rms_e_y_m",), 3, 1.0),
    ("max |e_psi| [deg]", ("max_abs_e_psi_deg",), 2, 1.0),
    ("max |a_y| [m/s^2]", ("max_abs_a_y_mps2",), 2, 1.0),
    ("time |a_y| > 0.4 g [s]", ("time_above_0p4g_s",), 2, 1.0),
    ("the path's own time > 0.4 g [s]", ("path_time_above_0p4g_s",), 2, 1.0),
    ("max |delta| cmd [deg]", ("max_abs_command_deg",), 2, 1.0),
    ("max |d delta/dt| cmd [deg/s]", ("max_abs_command_rate_degps",), 2, 1.0),
    ("enabled frames at the rate limit [-]", ("rate_limited_fraction",), 3, 1.0),
    ("steering limits respected", ("steering_limits_respected",), 0, 1.0),
    ("ACTIVE cycles hard-feasible [-]", ("hard_feasible_fraction",), 3, 1.0),
    ("fallbacks", ("fallbacks",), 0, 1.0),
    ("MPC update + solve wall time p50 [ms]", ("wall_time_s", "p50"), 3, 1e3),
    ("MPC update + solve wall time p99 [ms]", ("wall_time_s", "p99"), 3, 1e3),
    ("bus load [%]", ("bus_load_percent",), 1, 1.0),
)


def _fmt(v: object, digits: int = 3) -> str:
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def _cell(m: dict, key: tuple[str, ...], digits: int, scale: float) -> str:
    v: object = m
    for k in key:
        v = v.get(k) if isinstance(v, dict) else None
    if isinstance(v, float):
        v *= scale
    return _fmt(v, digits)


def paper_report(metrics: list[dict], figures: list[Path], out: Path, elapsed_s: float,
                 profiles: tuple[str, ...]) -> str:
    """The Markdown report of the matrix: per scenario a table with every profile's robust and
    conventional runs side by side, then the paper's claims per profile, then the figures."""
    by = {(m["scenario"], m["profile"], m["controller"]): m for m in metrics}
    columns = [(p, c) for p in profiles for c in CONTROLLERS]
    lines = ["# The paper's experiments, measured", "",
             f"Six scenarios x {len(profiles)} profile{'s' if len(profiles) > 1 else ''} "
             f"({', '.join(profiles)}) x robust and conventional, lockstep on the virtual CAN "
             f"bus, {elapsed_s:.0f} s in all. Every number below is computed from the recording "
             "(command frames) and the plant's ground truth; rerun with "
             "`python -m hil paper --out DIR`.", ""]
    for name in PAPER_MATRIX:
        runs = [by[(name, p, c)] for p, c in columns]
        r = runs[0]
        lines += [f"## {name}", "",
                  f"speed {r['speed_mps']:.1f} m/s, mu {r['friction']}, true mass "
                  f"{r['mass_kg']:.0f} kg, bank tan {r['bank_tan']}; the reference itself "
                  f"demands {r['reference_peak_lat_accel_mps2']:.2f} m/s^2 "
                  f"({r['reference_peak_lat_accel_g']:.2f} g).", "",
                  "| metric | " + " | ".join(m["label"] for m in runs) + " |",
                  "|---|" + "---|" * len(runs)]
        for label, key, digits, scale in ROWS:
            cell = label.replace("|", "\\|")  # a bare | would end the Markdown cell
            lines.append(f"| {cell} | "
                         + " | ".join(_cell(m, key, digits, scale) for m in runs) + " |")
        lines.append("")
        for m in runs:
            act = m["constraint_active_fraction"]
            active = ", ".join(f"{k} {100 * v:.0f} %" for k, v in act.items() if v > 0)
            lines.append(f"{m['label']}: share of cycles with a constraint active: "
                         f"{active or 'none'}.  ")
        lines.append("")
    for profile in profiles:
        sub = {(s, c): m for (s, p, c), m in by.items() if p == profile}
        lines += [f"## The paper's claims, {profile} profile", "", *claims(sub), ""]
    lines += ["## Figures", ""]
    lines += [f"![{p.parent.name} {p.stem}]({p.relative_to(out)})" for p in figures]
    return "\n".join(lines) + "\n"


def claims(by: dict) -> list[str]:
    """The paper's claims judged on one profile's runs, ``by[(scenario, controller)]``."""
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
