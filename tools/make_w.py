"""Make the shipped W of the default car: ``python -m tools.make_w``.

    python -m tools.make_w [--out configs/w_default_car.toml] [--runs-dir out/w_runs]
                           [--quantile 0.99] [--source truth|estimate] [--reuse]

Runs :data:`RUNS` (lockstep, the tubesteer robust controller with its defaults, each recorded
to RUNS_DIR/NAME/traffic.mcap): the paper's double lane change and the ISO 3888-1 lane change
over mass 1100-1412 kg (yaw inertia scaled with the mass), friction 0.4-1.0, bank 0-0.1 and
speeds 40-100 km/h, each to the path's end. Then ``python -m controller identify-w`` of all
recordings (the controller's model with its default car and actuator belief) writes the box to
``--out``.
``--reuse`` skips runs whose recording exists. About 12 runs of 3-6 s each on one core.
See docs/identification.md.
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import tomli_w

from controller.identify import residuals
from controller.node.params import profile_defaults

if TYPE_CHECKING:
    from hil.scenario import Scenario

NOMINAL_MASS_KG = 1412.0
NOMINAL_YAW_INERTIA_KGM2 = 1523.0


@dataclass(frozen=True)
class WRun:
    """One run of the matrix: a packaged scenario with the plant's car, road and speed set."""

    base: str
    speed_kmh: float
    mass_kg: float
    friction: float
    bank_tan: float

    @property
    def name(self) -> str:
        return (f"w_{LABELS[self.base]}_{self.speed_kmh:g}kph_m{self.mass_kg:g}"
                f"_mu{self.friction:g}_bank{self.bank_tan:g}")


DLC = "paper_60kph_mu04_nominal"     # 3.5 m double lane change, 50 m transitions
ISO = "iso3888_1_60kph_mu1"          # ISO 3888-1 lane change
LABELS = {DLC: "dlc", ISO: "iso3888"}

#: the run matrix of the shipped W (the command's inputs)
RUNS: tuple[WRun, ...] = (
    WRun(DLC, 60.0, 1412.0, 0.4, 0.0),
    WRun(DLC, 60.0, 1100.0, 0.4, 0.0),
    WRun(DLC, 60.0, 1412.0, 0.4, 0.1),
    WRun(DLC, 60.0, 1256.0, 1.0, 0.05),
    WRun(DLC, 80.0, 1412.0, 0.6, 0.0),
    WRun(DLC, 80.0, 1100.0, 0.6, 0.0),
    WRun(DLC, 80.0, 1412.0, 0.6, 0.1),
    WRun(DLC, 80.0, 1100.0, 1.0, 0.1),
    WRun(DLC, 40.0, 1412.0, 0.4, 0.1),
    WRun(DLC, 40.0, 1100.0, 1.0, 0.0),
    WRun(ISO, 50.0, 1100.0, 1.0, 0.05),
    WRun(DLC, 100.0, 1256.0, 1.0, 0.0),
)


def run_scenario(run: WRun, seed: int, base: Scenario) -> Scenario:
    """The scenario of ``run``: its ``base`` (the packaged scenario, loaded) with the run's car,
    road, sensor seed and duration, driven at the run's speed (:func:`hil.scenario.with_speed`)."""
    from hil.scenario import scenario_from_dict, with_speed

    doc = tomllib.loads(base.text)
    doc["name"] = run.name
    doc["description"] = (f"W identification: {run.base} at {run.speed_kmh:g} km/h, "
                          f"{run.mass_kg:g} kg, mu {run.friction:g}, bank {run.bank_tan:g}")
    # to the path's end (the cycles beyond it are not used)
    doc["duration_s"] = round(math.floor(base.path.length_m / (run.speed_kmh / 3.6) * 10.0)
                              / 10.0, 1)
    doc["vehicle"] = {**doc.get("vehicle", {}), "mass_kg": run.mass_kg,
                      "yaw_inertia_kgm2": round(NOMINAL_YAW_INERTIA_KGM2 * run.mass_kg
                                                / NOMINAL_MASS_KG, 1)}
    doc["road"] = {**doc.get("road", {}), "friction": run.friction, "bank_tan": run.bank_tan}
    doc["sensors"] = {**doc.get("sensors", {}), "seed": seed}
    scenario = scenario_from_dict(doc, source=f"tools.make_w:{run.name}",
                                  text=tomli_w.dumps(doc))
    return with_speed(scenario, run.speed_kmh / 3.6)


def run_matrix(runs_dir: Path, reuse: bool = False) -> list[Path]:
    """Run :data:`RUNS` into ``runs_dir``; the recordings' paths."""
    from hil.harness import RunSpec, run_lockstep
    from hil.scenario import load_scenario

    bases = {name: load_scenario(name) for name in LABELS}
    out = []
    for i, run in enumerate(RUNS):
        rec = runs_dir / run.name / "traffic.mcap"
        if not (reuse and rec.exists()):
            data = run_lockstep(run_scenario(run, i + 1, bases[run.base]), RunSpec(),
                                runs_dir / run.name)
            print(f"  {run.name}: {len(data.cycles)} cycles", file=sys.stderr)
        out.append(rec)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.make_w", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="configs/w_default_car.toml", metavar="FILE.toml",
                        help="where the W goes (default: configs/w_default_car.toml)")
    parser.add_argument("--runs-dir", default="out/w_runs", metavar="DIR",
                        help="the runs' recordings (default: out/w_runs)")
    parser.add_argument("--quantile", type=float, default=0.99, metavar="Q",
                        help="share of |residual| the box covers, per state (default 0.99)")
    parser.add_argument("--source", choices=residuals.SOURCES, default="truth",
                        help="z from the plant's truth (default) or the controller's estimate")
    parser.add_argument("--reuse", action="store_true",
                        help="keep recordings that exist instead of running them again")
    args = parser.parse_args(argv)
    try:
        residuals.check_quantile(args.quantile)
    except ValueError as exc:
        parser.error(str(exc))
    recordings = [str(p) for p in run_matrix(Path(args.runs_dir), args.reuse)]
    params = profile_defaults("tubesteer")
    box, samples = residuals.identify(recordings, params, args.quantile, args.source)
    mine = ["python", "-m", "tools.make_w", *(argv if argv is not None else sys.argv[1:])]
    header = (f"# made by: {shlex.join(mine)} (the runs: tools/make_w.py RUNS, "
              "docs/identification.md)\n")
    command = residuals.command_line(recordings, args.out, args.quantile, args.source)
    text = header + residuals.w_toml(box, args.quantile, samples, command, params, args.source)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text, encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
