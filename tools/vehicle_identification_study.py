"""What ``identify-vehicle`` buys the controller on cars unlike its belief
(``python -m tools.vehicle_identification_study``). Not a test.

For each car: a test drive (the 60 km/h lane change of ``paper_60kph_mu04_nominal`` on mu 1.0,
recorded), ``python -m controller identify-vehicle`` on its recording (the mass and the axle
distances held, as a scale gives them), then the judged run, the 80 km/h lane change of
``paper_80kph_mu06_nominal`` on mu 0.9, with the tubesteer robust controller believing Table 1's
car (with the car's mass, where that differs), the identified car, and the true one. Prints a
markdown table of max abs e_y and writes the rows as JSON.
"""

from __future__ import annotations

import sys
import tempfile
from dataclasses import replace
from pathlib import Path

from controller.__main__ import main as controller_main
from controller.node.params import load_params, profile_defaults
from hil.harness import RunSpec, run_lockstep
from hil.report import run_metrics
from hil.scenario import load_scenario, with_values
from tools.study_cli import study_parser, write_rows

#: the plants' cars: label -> the scenario's [vehicle] keys (Table 1's car elsewhere)
CARS: dict[str, dict[str, float]] = {
    "Table 1's": {},
    "front tyres 42 kN/rad (-30 %)": {"cornering_stiffness_front_npr": 42000.0},
    "rear tyres 140 kN/rad (+27 %)": {"cornering_stiffness_rear_npr": 140000.0},
    "1900 kg": {"mass_kg": 1900.0},
    "yaw inertia 2800 kg m^2": {"yaw_inertia_kgm2": 2800.0},
    "1900 kg, 2800 kg m^2, tyres 50 / 90 kN/rad": {
        "mass_kg": 1900.0, "yaw_inertia_kgm2": 2800.0,
        "cornering_stiffness_front_npr": 50000.0, "cornering_stiffness_rear_npr": 90000.0},
}
DRIVE = ("paper_60kph_mu04_nominal", {"road.friction": 1.0})
JUDGED = ("paper_80kph_mu06_nominal", {"road.friction": 0.9})
FITTED = ("cornering_stiffness_front_npr", "cornering_stiffness_rear_npr", "yaw_inertia_kgm2")


def _plant(name: str, values: dict[str, float], car: dict[str, float]):
    return with_values(load_scenario(name), {**values,
                                             **{f"vehicle.{k}": v for k, v in car.items()}})


def study(work: Path) -> list[dict]:
    """Every car of :data:`CARS`: its identified parameters and the judged run's max e_y with
    each belief."""
    base = profile_defaults("tubesteer")
    rows = []
    for i, (label, car) in enumerate(CARS.items()):
        drive = work / f"drive{i}"
        run_lockstep(_plant(*DRIVE, car), RunSpec(), drive)
        known = work / f"known{i}.toml"  # what a scale gives: the mass
        known.write_text(f"[vehicle]\nmass_kg = {car.get('mass_kg', base.vehicle.mass_kg)}\n")
        out = work / f"car{i}.toml"
        if controller_main(["identify-vehicle", str(drive / "traffic.mcap"), "--config",
                            str(known), "--out", str(out)]) != 0:
            raise RuntimeError(f"identify-vehicle failed on the drive of {label}")
        identified = load_params(out).vehicle
        beliefs = {
            "belief": load_params(known).vehicle,
            "identified": identified,
            "true": replace(base.vehicle, **car),
        }
        judged = _plant(*JUDGED, car)
        e_y = {}
        for name, vehicle in beliefs.items():
            data = run_lockstep(judged, RunSpec(), setup=replace(base, vehicle=vehicle))
            e_y[name] = run_metrics(data)["max_abs_e_y_m"]
        true = beliefs["true"]
        rows.append({"car": label, "identified": {k: getattr(identified, k) for k in FITTED},
                     "error": {k: getattr(identified, k) / getattr(true, k) - 1.0
                               for k in FITTED},
                     "max_abs_e_y_m": e_y})
        print(f"{label}: done", file=sys.stderr)
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| the plant's car | identified front / rear / yaw inertia (error) | max abs e_y "
             "[m]: belief / identified / true |", "|---|---|---|"]
    for r in rows:
        ident = " / ".join(f"{r['identified'][k]:.0f} ({r['error'][k]:+.1%})" for k in FITTED)
        e = r["max_abs_e_y_m"]
        lines.append(f"| {r['car']} | {ident} | {e['belief']:.3f} / {e['identified']:.3f} / "
                     f"{e['true']:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = study_parser("python -m tools.vehicle_identification_study", __doc__,
                        "out/vehicle_identification.json", workers=False).parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="vehicle-id-") as work:
        rows = study(Path(work))
    return write_rows(rows, args.output, table)


if __name__ == "__main__":
    raise SystemExit(main())
