"""The tubesteer controller on cars unlike its belief, with and without the online understeer
estimate (``python -m tools.cars_unlike_the_belief``). Not a test.

Each car of :data:`CARS` drives the 3.5 m double lane change of ``paper_80kph_mu06_nominal``
on mu 0.9 at 60, 80 and 100 km/h, its transitions 0.75 m long per km/h (45, 60 and 75 m: the
path asks 2.8 m/s^2 at every speed, within the 0.4 g the controller keeps; lockstep, sensor
seed 1), the robust tubesteer controller believing Table 1's car: once as configured (its
model's car following the understeer gradient and yaw term it estimates) and once with
``[lookahead.understeer] enabled = false``. ``--believed``: the controller's ``[vehicle]`` is
each car as it is instead (what a user who configures the car has). Prints a markdown table of
max abs e_y and the share of command frames at the rate limit, and writes the rows as JSON.
"""

from __future__ import annotations

from dataclasses import fields, replace

from controller.node.params import load_params, profile_defaults
from hil.harness import RunSpec, run_lockstep
from hil.report import run_metrics
from hil.scenario import Scenario, load_scenario, with_values
from tools.study_cli import check_workers, run_parallel, study_parser, write_rows

#: the plants' cars: label -> the scenario's [vehicle] keys (Table 1's car elsewhere).
#: CommonRoad's vehicles 1 and 2 (commonroad-vehicle-models) with their normalised cornering
#: stiffness of 20.89 per rad at the static axle loads, per tyre: both are neutral (K = 0).
CARS: dict[str, dict[str, float]] = {
    "Table 1's (K 0.0046)": {},
    "CommonRoad BMW 320i (K 0)": {
        "mass_kg": 1093.3, "yaw_inertia_kgm2": 1791.6, "cg_to_front_m": 1.156,
        "cg_to_rear_m": 1.422, "cg_height_m": 0.574,
        "cornering_stiffness_front_npr": 61800.0, "cornering_stiffness_rear_npr": 50200.0},
    "CommonRoad Ford Escort (K 0)": {
        "mass_kg": 1225.9, "yaw_inertia_kgm2": 1538.9, "cg_to_front_m": 0.883,
        "cg_to_rear_m": 1.508, "cg_height_m": 0.557,
        "cornering_stiffness_front_npr": 79200.0, "cornering_stiffness_rear_npr": 46400.0},
    "SUV 2100 kg, 3900 kg m^2, 75 / 85 kN/rad (K 0.0017)": {
        "mass_kg": 2100.0, "yaw_inertia_kgm2": 3900.0, "cg_to_front_m": 1.35,
        "cg_to_rear_m": 1.55, "cg_height_m": 0.7,
        "cornering_stiffness_front_npr": 75000.0, "cornering_stiffness_rear_npr": 85000.0},
    "1900 kg, 2800 kg m^2 (K 0.0062)": {"mass_kg": 1900.0, "yaw_inertia_kgm2": 2800.0},
    "yaw inertia 3500 kg m^2 (K 0.0046)": {"yaw_inertia_kgm2": 3500.0},
    "front tyres 42 kN/rad (K 0.0086)": {"cornering_stiffness_front_npr": 42000.0},
}
SPEEDS_KMH = (60.0, 80.0, 100.0)
TRANSITION_M_PER_KMH = 0.75
JUDGED = ("paper_80kph_mu06_nominal", {"road.friction": 0.9, "road.bank_tan": 0.0})
ESTIMATE = {"with the estimate": True, "without": False}


def lane_change(car: str, speed_kmh: float) -> Scenario:
    """The judged lane change of the module docstring, driven by ``car`` (a key of
    :data:`CARS`) at ``speed_kmh`` [km/h]."""
    name, values = JUDGED
    transition = TRANSITION_M_PER_KMH * speed_kmh
    length = 40.0 + 2 * transition + 30.0 + 70.0  # the lead-in, hold and lead-out of the base
    return with_values(load_scenario(name), {
        **values, "initial.speed_kmh": speed_kmh, "path.transition_m": transition,
        "duration_s": round(length / (speed_kmh / 3.6), 1),
        **{f"vehicle.{k}": v for k, v in CARS[car].items()}})


def _run(car: str, speed_kmh: float, estimate: bool, config: str | None,
         believed: bool = False) -> dict:
    scenario = lane_change(car, speed_kmh)
    base = profile_defaults("tubesteer") if config is None else load_params(config,
                                                                            profile="tubesteer")
    if believed:
        known = {f.name for f in fields(base.vehicle)}
        base = replace(base, vehicle=replace(base.vehicle, **{
            k: v for k, v in CARS[car].items() if k in known}))
    lookahead = replace(base.lookahead,
                        understeer=replace(base.lookahead.understeer, enabled=estimate))
    m = run_metrics(run_lockstep(scenario, RunSpec(), setup=replace(base, lookahead=lookahead)))
    return {"car": car, "speed_kmh": speed_kmh, "estimate": estimate,
            "max_abs_e_y_m": m["max_abs_e_y_m"],
            "rate_limited_fraction": m["rate_limited_fraction"]}


def study(workers: int, config: str | None = None, believed: bool = False) -> list[dict]:
    """Every car, speed and estimate setting of the module docstring, on ``workers``
    processes; ``config`` a controller config laid over the tubesteer defaults, ``believed``
    the controller believing each car as it is."""
    jobs = [(car, v, on, config, believed) for car in CARS for v in SPEEDS_KMH
            for on in ESTIMATE.values()]
    return run_parallel(_run, jobs, workers)


def table(rows: list[dict]) -> str:
    head = " | ".join(f"{v:.0f} km/h" for v in SPEEDS_KMH)
    lines = [f"| the plant's car | max abs e_y [m] (frames at the rate limit), with the "
             f"estimate / without: {head} |", "|---|" + "---|" * len(SPEEDS_KMH)]
    at = {(r["car"], r["speed_kmh"], r["estimate"]): r for r in rows}

    def cell(car: str, v: float) -> str:
        on, off = at[car, v, True], at[car, v, False]
        return (f"{on['max_abs_e_y_m']:.3f} ({on['rate_limited_fraction']:.0%}) / "
                f"{off['max_abs_e_y_m']:.3f} ({off['rate_limited_fraction']:.0%})")

    for car in CARS:
        lines.append(f"| {car} | " + " | ".join(cell(car, v) for v in SPEEDS_KMH) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = study_parser("python -m tools.cars_unlike_the_belief", __doc__,
                          "out/cars_unlike_the_belief.json")
    parser.add_argument("--config", metavar="FILE.toml",
                        help="a controller config laid over the tubesteer defaults")
    parser.add_argument("--believed", action="store_true",
                        help="the controller's [vehicle] each car as it is (default: Table 1's)")
    args = parser.parse_args(argv)
    check_workers(parser, args)
    if args.config is not None:
        try:
            load_params(args.config, profile="tubesteer")
        except ValueError as exc:
            parser.error(f"argument --config: {exc}")
    return write_rows(study(args.workers, args.config, args.believed), args.output, table)


if __name__ == "__main__":
    raise SystemExit(main())
