"""Judge a run: metrics from the recording and the ground truth (report.json).

The steering limits are checked on the command frames as recorded, decoded back with the DBC,
not on the controller's own view of what it sent. Tracking metrics are taken over the engaged
part of the run while the car is on the reference path (after its start, before its end), so
that the straight run-out past the path's end does not count as tracking error.
"""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from controller.law.limiter import SteeringLimits
from controller.law.model import G_MPS2
from controller.node.modes import NodeConfig
from dbc.codec import Decoded, Receiver, VehicleDatabase, load_database
from dbc.secoc import SecOcReceiver
from hil import cones, geometry
from hil.harness import RunData, judged_mask, truth_arrays
from hil.mcap_reader import iter_frames

A_Y_LIMIT_MPS2 = 0.4 * G_MPS2
#: a command step counts as at the rate limit within this much of the largest admissible step
RATE_LIMIT_TOLERANCE_RAD = 1e-6
#: a QP solution is hard-feasible when every slack is at most this (in the slack's own unit)
SLACK_TOLERANCE = 1e-9
CAN_BITRATE = 500_000


def frame_bits(dlc: int) -> int:
    """Worst-case bits of a classic CAN 2.0A data frame with ``dlc`` bytes, stuff bits included
    (47 + 8 n fixed bits, of which 34 + 8 n are stuffed, at most one stuff bit per 4)."""
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


def _receiver(db: VehicleDatabase, key: bytes | None) -> Receiver:
    """A receiver of the recorded frames as the run's nodes received them: with the run's key
    (:attr:`hil.harness.RunData.key`) the frames that fail authentication (a forger's) are
    not the controller's nor the driver's."""
    return Receiver(db, authentication=None if key is None else SecOcReceiver(key))


def _syncs(db: VehicleDatabase, names: tuple[str, ...]) -> set[int]:
    """The frame ids of the freshness syncs of ``names``: a keyed receiver must take them too."""
    return {db.spec(sync).frame_id for n in names if (sync := db.sync_for(n)) is not None}


def command_limits(frames: list, db: VehicleDatabase,
                   limits: SteeringLimits | None = None, key: bytes | None = None
                   ) -> dict[str, Any]:
    """Max |angle| and max |rate| of the SteeringCommand frames as recorded [deg, deg/s], and
    the share of enabled frames at ``limits``' rate limit (the run's; default SteeringLimits);
    with the run's ``key``, of the authentic frames only."""
    limits = limits or SteeringLimits()
    spec = db.spec("SteeringCommand")
    rx, syncs = _receiver(db, key), _syncs(db, ("SteeringCommand",))
    angles, times, enabled = [], [], []
    for msg in frames:
        if msg.arbitration_id in syncs:
            rx.check(msg)
        if msg.arbitration_id != spec.frame_id:
            continue
        d = rx.check(msg)
        if isinstance(d, Decoded):
            angles.append(d.values["SteerAngleCmd"])
            times.append(msg.timestamp)
            enabled.append(bool(d.values["SteerEnable"]))
    a, t = np.array(angles), np.array(times)
    # enabled frames whose step from the frame before is the limiter's largest admissible one
    # (by default 15 deg/s x 20 ms on the wire's 2e-5 rad grid), within RATE_LIMIT_TOLERANCE_RAD
    on = np.array(enabled[1:], dtype=bool)
    at_limit = (np.abs(np.diff(a)) >= limits.max_step_rad - RATE_LIMIT_TOLERANCE_RAD
                if a.size > 1 else np.zeros(0, dtype=bool))
    cycle = spec.cycle_time_s or 0.02
    if a.size > 1:
        max_step = float(np.degrees(np.abs(np.diff(a)).max()))
        min_gap = float(np.diff(t).min())
        # also the rate over the bus time stamps, between each frame and the first one at
        # least 0.9 cycle later (two commands back to back are caught inside that window);
        # it includes the jitter of compute and transport, so it reads a little high
        j = np.searchsorted(t, t + 0.9 * cycle)
        k = np.nonzero(j < a.size)[0]
        windowed = np.abs(a[j[k]] - a[k]) / (t[j[k]] - t[k]) if k.size else np.zeros(1)
        stamped_rate = float(np.degrees(windowed.max()))
    else:
        max_step, min_gap, stamped_rate = 0.0, cycle, 0.0
    return {
        "command_frames": int(a.size),
        "max_abs_command_deg": float(np.degrees(np.abs(a).max())) if a.size else 0.0,
        # the limiter's guarantee: successive commands, per nominal cycle
        "max_abs_command_rate_degps": max_step / cycle,
        "max_abs_command_step_deg": max_step,
        "max_abs_command_rate_timestamped_degps": stamped_rate,
        "min_command_spacing_s": min_gap,
        "enabled_command_frames": int(sum(enabled)),
        "rate_limited_fraction": float(at_limit[on].mean()) if on.any() else 0.0,
    }


def driver_override_releases(frames: list, db: VehicleDatabase, torque_threshold_nm: float,
                             key: bytes | None = None) -> list[dict[str, Any]]:
    """Each takeover by the driver while the controller steered, and how long the controller
    took to let go, from the frames as recorded: the action's time is the first DriverRequest
    frame that shows it (BrakePressed rising, or |DriverSteerTorque| reaching
    ``torque_threshold_nm`` [N m]) while the last SteeringCommand was enabled; the release is the
    first SteeringCommand after it with SteerEnable clear. ``at_s`` counts from the first frame;
    ``released_after_s`` [s] is None when the controller never let go. With the run's ``key``
    only the authentic frames count (a forged takeover is not one)."""
    names = {db.spec(n).frame_id: n for n in ("DriverRequest", "SteeringCommand")}
    rx, syncs = _receiver(db, key), _syncs(db, ("DriverRequest", "SteeringCommand"))
    t0 = frames[0].timestamp if frames else 0.0
    enabled = braking = over = False
    waiting: list[dict[str, Any]] = []
    out: list[dict[str, Any]] = []
    for msg in frames:
        if msg.arbitration_id in syncs:
            rx.check(msg)
        name = names.get(msg.arbitration_id)
        if name is None:
            continue
        d = rx.check(msg)
        if not isinstance(d, Decoded):
            continue
        if name == "SteeringCommand":
            enabled = bool(d.values["SteerEnable"])
            if not enabled:
                for event in waiting:
                    event["released_after_s"] = msg.timestamp - event.pop("_t")
                waiting = []
            continue
        brake = bool(d.values["BrakePressed"])
        torque = abs(d.values["DriverSteerTorque"]) >= torque_threshold_nm
        for action, now, before in (("brake", brake, braking), ("steer_torque", torque, over)):
            if now and not before and enabled:
                event = {"action": action, "at_s": msg.timestamp - t0,
                         "released_after_s": None, "_t": msg.timestamp}
                out.append(event)
                waiting.append(event)
        braking, over = brake, torque
    for event in waiting:
        event.pop("_t")
    return out


def shadow_comparison(data: RunData) -> dict[str, Any]:
    """How the controller's plan compared with the driver's steering over the SHADOW cycles:
    the law's request (before the limiter) against the wheel angle measured in the same
    cycle [deg], RMS and max of the difference. Lockstep cycles and a real-time run's
    internals rows alike."""
    rows = [c.as_dict() for c in data.cycles] + data.internals
    diffs = np.array([r["requested_rad"] - r["measured_rad"] for r in rows
                      if r.get("mode") == "SHADOW" and r.get("requested_rad") is not None
                      and r.get("measured_rad") is not None])
    if not diffs.size:
        return {"cycles": 0, "rms_difference_deg": math.nan, "max_difference_deg": math.nan}
    return {"cycles": int(diffs.size),
            "rms_difference_deg": float(np.degrees(np.sqrt(np.mean(diffs**2)))),
            "max_difference_deg": float(np.degrees(np.abs(diffs).max()))}


def _percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    v = np.array(values)
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max())}


def hard_feasible_fraction(data: RunData) -> float:
    """The share of ACTIVE cycles whose QP was solved (no fallback) with zero slack: the hard
    QP was feasible there. Lockstep cycles and a real-time run's internals rows alike, as rows
    (CycleRecord.as_dict)."""
    ok = total = 0
    for r in [c.as_dict() for c in data.cycles] + data.internals:
        if r.get("mode") != "ACTIVE":
            continue
        total += 1
        slack = [v for v in (r.get("slack") or []) if v is not None]
        ok += bool(r.get("solver_status") == "solved" and not r.get("fallback")
                   and all(v <= SLACK_TOLERANCE for v in slack))
    return ok / total if total else math.nan


def run_metrics(data: RunData, db: VehicleDatabase | None = None) -> dict[str, Any]:
    db = db or load_database()
    sc = data.scenario
    truth = truth_arrays(data)
    t = truth["time_s"]
    judged = judged_mask(data, truth)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.01
    e_y = np.abs(truth["e_y_m"][judged])
    e_psi = np.abs(truth["e_psi_rad"][judged])
    a_y = np.abs(truth["lat_accel_mps2"][judged])
    frames = list(iter_frames(data.recording)) if data.recording is not None else data.frames
    limits = command_limits(frames, db, data.setup.limits if data.setup is not None else None,
                            data.key)
    bits = sum(frame_bits(len(m.data)) for m in frames)
    # the span the frames cover (a real-time run has start-up and tear-down around it)
    duration = (frames[-1].timestamp - frames[0].timestamp) if len(frames) > 1 else sc.duration_s
    # fallback cycles solved nothing: they would dilute the activity and the solve times
    cycles = [c for c in data.cycles if c.mpc is not None and not c.mpc.fallback]
    fallbacks = sum(1 for c in data.cycles if c.mpc is not None and c.mpc.fallback)
    n = max(len(cycles), 1)
    active_names = ("lateral_error", "heading_error", "lateral_acceleration", "input_bound",
                    "rate", "applied_rate", "terminal")
    active = {k: sum(getattr(c.mpc.active, k) for c in cycles) / n for k in active_names}
    slack_names = ("lateral_error_m", "heading_error_rad", "lateral_acceleration_mps2",
                   "applied_rate_rad", "terminal")
    slack_max = {k: max((getattr(c.mpc.slack, k) for c in cycles), default=0.0)
                 for k in slack_names}
    status = Counter(c.mpc.status.value for c in cycles)
    corridors = None
    if sc.corridors is not None:
        strikes = cones.cone_strikes(sc.corridors.layout, truth["x_m"], truth["y_m"],
                                        truth["yaw_rad"], sc.corridors.vehicle_length_m,
                                        sc.corridors.vehicle_width_m)
        corridors = {"cone_strikes": int(strikes.count)}
    modes = Counter([c.mode.name for c in data.cycles] + [r["mode"] for r in data.internals])
    node = data.setup.node if data.setup is not None else NodeConfig()
    overrides = driver_override_releases(frames, db, node.driver_torque_threshold_nm, data.key)
    return {
        "scenario": sc.name,
        "profile": data.spec.profile,
        "controller": data.spec.controller,
        "label": data.spec.label,
        "tube": data.spec.tube_kind.value,
        "group": sc.group,
        "speed_mps": sc.speed_mps,
        "friction": sc.plant.road.friction,
        "mass_kg": sc.plant.vehicle.mass_kg,
        "bank_tan": round(math.tan(sc.plant.road.bank_angle_rad), 4),
        "reference_peak_lat_accel_mps2": sc.peak_demand_mps2,
        "reference_peak_lat_accel_g": sc.peak_demand_mps2 / G_MPS2,
        "judged_time_s": float(judged.sum() * dt),
        "max_abs_e_y_m": float(e_y.max()) if e_y.size else math.nan,
        "rms_e_y_m": float(np.sqrt(np.mean(e_y**2))) if e_y.size else math.nan,
        "max_abs_e_psi_deg": float(np.degrees(e_psi.max())) if e_psi.size else math.nan,
        "max_abs_a_y_mps2": float(a_y.max()) if a_y.size else math.nan,
        "time_above_0p4g_s": float((a_y > A_Y_LIMIT_MPS2).sum() * dt),
        "path_time_above_0p4g_s": geometry.time_above_lateral_acceleration_s(
            sc.path, sc.speed_mps, A_Y_LIMIT_MPS2),
        "hard_feasible_fraction": hard_feasible_fraction(data),
        "stayed_on_road": bool(e_y.size and e_y.max() < 1.75),
        **limits,
        "steering_limits_respected": bool(limits["max_abs_command_deg"] <= 25.0
                                          and limits["max_abs_command_rate_degps"] <= 15.0),
        "constraint_active_fraction": active,
        "slack_max": slack_max,
        "solver_status": dict(status),
        "fallbacks": fallbacks + sum(bool(r.get("fallback")) for r in data.internals),
        "solve_time_s": _percentiles([c.mpc.solve_time_s for c in cycles]),
        "wall_time_s": _percentiles([c.mpc.wall_time_s for c in cycles]
                                    + [r["wall_time_s"] for r in data.internals
                                       if r.get("wall_time_s") is not None
                                       and r.get("solver_status", "not_run") != "not_run"
                                       and not r.get("fallback")]),
        # lockstep waits for each cycle by construction; a real-time node counts its own
        "missed_deadlines": int(data.controller_counts.get("missed_deadlines", 0)),
        "modes": dict(modes),
        "frames_sent": data.frames_sent,
        "frames_recorded": len(frames) if data.recording is not None else data.frames_recorded,
        "rejected_by_controller": data.controller_rejections,
        "rejected_by_plant": data.plant_rejections,
        "bus_load_percent": 100.0 * bits / (duration * CAN_BITRATE) if duration else 0.0,
        "corridors": corridors,
        "shadow": shadow_comparison(data) if data.spec.shadow else None,
        "driver_overrides": overrides,
        "driver_overrides_not_released": sum(o["released_after_s"] is None for o in overrides),
        "driver_override_max_release_s": max(
            (o["released_after_s"] for o in overrides if o["released_after_s"] is not None),
            default=None),
    }


def write_json(metrics: dict[str, Any], path: Path) -> None:
    import json

    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        return v

    path.write_text(json.dumps(clean(metrics), indent=2) + "\n")
