"""The tubesteer controller with sensors and an EPS unlike the emulator's defaults
(``python -m tools.sensor_study``). Not a test.

Each variant sets the plant's ``[sensors]`` or ``[actuator]`` keys of the first column (and,
"engaged after 6 s", the scenario's: the driver drives the first 6 s straight ahead, on a
lead-in 110 m longer), the controller left as it is (its defaults believe the emulator's
defaults) but where a ``controller.SECTION.KEY`` sets its belief or turns an estimate off (as a
campaign's keys do), on two lane changes:
``paper_60kph_mu04_nominal`` and the 3.5 m lane change of ``tools.cars_unlike_the_belief`` at
80 km/h on mu 0.9 (2.8 m/s^2). Robust controller, lockstep, the scenarios' sensor seeds. Prints
a markdown table of max abs e_y, the share of command frames at the rate limit and the fault
the node ended in (but the path's end), and writes the rows as JSON.
"""

from __future__ import annotations

from hil.campaign_spec import case_setup, scenario_values
from hil.harness import RunSpec, run_lockstep
from hil.report import run_metrics
from hil.scenario import Scenario, load_scenario, with_values
from tools.cars_unlike_the_belief import lane_change
from tools.study_cli import check_workers, run_parallel, study_parser, write_rows

_OFFSET = {"actuator.fault": "offset", "actuator.fault_at_s": 0.0}


#: the controller without its online estimate of the pose's latency
_NOT_LEARNT = {"controller.pose_latency.enabled": False}


#: the controller without its online estimate of the heading's bias
_BIAS_NOT_LEARNT = {"controller.heading_bias.enabled": False}
#: the driver drives the first 6 s (straight, 110 m more of it), then engages
_LATER = {"driver.engage_at_s": 6.0, "path.lead_in_m": 150.0, "duration_s": 21.0}


def _believed(latency_s: float) -> dict[str, object]:
    """The controller's belief of the pose's latency."""
    return {"controller.estimator.pose_latency_s": latency_s}


#: label -> the plant's keys
VARIANTS: dict[str, dict[str, object]] = {
    "the emulator's defaults": {},
    "pose 20 ms late": {"sensors.pose_latency_s": 0.02},
    "pose 40 ms late": {"sensors.pose_latency_s": 0.04},
    "pose 60 ms late": {"sensors.pose_latency_s": 0.06},
    "pose 100 ms late": {"sensors.pose_latency_s": 0.1},
    "pose 40 ms late, not learnt": {"sensors.pose_latency_s": 0.04, **_NOT_LEARNT},
    "pose 100 ms late, not learnt": {"sensors.pose_latency_s": 0.1, **_NOT_LEARNT},
    "pose 40 ms late, believed": {"sensors.pose_latency_s": 0.04, **_believed(0.04)},
    "pose 100 ms late, believed": {"sensors.pose_latency_s": 0.1, **_believed(0.1)},
    "pose 40 ms late, believed 100 ms": {"sensors.pose_latency_s": 0.04, **_believed(0.1)},
    "pose 100 ms late, believed 40 ms": {"sensors.pose_latency_s": 0.1, **_believed(0.04)},
    "pose not late, believed 40 ms": _believed(0.04),
    "vehicle dynamics 20 ms late": {"sensors.dynamics_latency_s": 0.02},
    "position noise 0.1 m (0.02)": {"sensors.position_noise_m": 0.1},
    "position 0.2 m off across the path": {"sensors.position_bias_y_m": 0.2},
    "heading noise 0.01 rad": {"sensors.heading_noise_rad": 0.01},
    "heading 0.01 rad off": {"sensors.heading_bias_rad": 0.01},
    "heading 0.01 rad off, not learnt": {"sensors.heading_bias_rad": 0.01, **_BIAS_NOT_LEARNT},
    "heading 0.01 rad off, engaged after 6 s": {"sensors.heading_bias_rad": 0.01, **_LATER},
    "heading 0.01 rad off, engaged after 6 s, not learnt": {
        "sensors.heading_bias_rad": 0.01, **_LATER, **_BIAS_NOT_LEARNT},
    "heading 0.03 rad off, engaged after 6 s": {"sensors.heading_bias_rad": 0.03, **_LATER},
    "gyro 0.01 rad/s off": {"sensors.yaw_rate_bias_radps": 0.01},
    "accelerometer 0.3 m/s^2 off": {"sensors.lat_accel_bias_mps2": 0.3},
    "road wheel 0.005 rad off the EPS's angle": {**_OFFSET, "actuator.fault_offset_rad": 0.005},
    "road wheel 0.01 rad off the EPS's angle": {**_OFFSET, "actuator.fault_offset_rad": 0.01},
    "EPS angle reported 0.004 rad off": {"sensors.steer_angle_bias_rad": 0.004},
    "EPS angle reported 0.01 rad off": {"sensors.steer_angle_bias_rad": 0.01},
}
SCENARIOS = ("paper_60kph_mu04_nominal", "lane change 80 km/h, mu 0.9")


def scenario(name: str) -> Scenario:
    if name == SCENARIOS[1]:
        return with_values(lane_change("Table 1's (K 0.0046)", 80.0), {"road.friction": 0.9})
    return load_scenario(name)


def drive(variant: str, scenario_name: str) -> dict:
    """One run: ``variant`` (a key of :data:`VARIANTS`) on ``scenario_name``; its JSON row."""
    values = VARIANTS[variant]
    data = run_lockstep(with_values(scenario(scenario_name), scenario_values(values)), RunSpec(),
                        setup=case_setup({}, values, "tubesteer"))
    m = run_metrics(data)
    last = data.cycles[-1]
    return {"variant": variant, "scenario": scenario_name,
            "max_abs_e_y_m": m["max_abs_e_y_m"],
            "rate_limited_fraction": m["rate_limited_fraction"],
            "last_mode": last.mode.name, "last_reason": last.reason.name}


def study(workers: int) -> list[dict]:
    return run_parallel(drive, [(v, s) for v in VARIANTS for s in SCENARIOS], workers)


def table(rows: list[dict]) -> str:
    at = {(r["variant"], r["scenario"]): r for r in rows}
    lines = ["| the plant | " + " | ".join(SCENARIOS) + " |", "|---|" + "---|" * len(SCENARIOS)]

    def cell(r: dict) -> str:
        # (the path's end is where every run stops steering)
        faulted = r["last_mode"] == "FAULT" and r["last_reason"] != "PATH_END"
        end = f", {r['last_mode']} {r['last_reason']}" if faulted else ""
        return f"{r['max_abs_e_y_m']:.3f} m ({r['rate_limited_fraction']:.0%}{end})"

    for v in VARIANTS:
        lines.append(f"| {v} | " + " | ".join(cell(at[v, s]) for s in SCENARIOS) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = study_parser("python -m tools.sensor_study", __doc__, "out/sensor_study.json")
    args = parser.parse_args(argv)
    check_workers(parser, args)
    return write_rows(study(args.workers), args.output, table)


if __name__ == "__main__":
    raise SystemExit(main())
