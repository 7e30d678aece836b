"""``python -m controller identify-w``: the residual box W of the tubesteer model, from recordings.

    python -m controller identify-w RECORDING.mcap... --out w.toml [--quantile 0.99]
                                    [--source truth|estimate] [--config FILE.toml]
                                    [--disturbance estimate|zero] [--scenario NAME_OR_FILE]

The one-step prediction residual of the controller's own model (:mod:`lookahead_model`, with the
vehicle, actuator belief and sample time of ``--config``, else the tubesteer defaults), on the
stages the QP predicts. The QP's stage k starts when the command sent at cycle k reaches the
wheel, tau_k = t_k + dead_time (t_k the SteeringCommand frame's bus time), and holds that command
u_k for one sample T, so

    w_k = z(tau_k + T) - (Ad z(tau_k) + Bu u_k + Br r_k + Br_end r_(k+1) + Bd d_k)

with Ad, Bu, Br, Br_end, Bd the discretisation over T of the model at the grid speed the
controller uses (``lookahead.grid.nearest``; u and d held, the road's yaw rate linear between
r_k and r_(k+1)), r_k = Vx kappa at the car's arc length at tau_k, r_(k+1) at tau_k + T, d_k the
controller's estimated disturbance of cycle k (``--disturbance zero``: 0), as the QP's
prediction of that cycle has them. Cycles count when the command of cycle k and of the next
cycle (T later) are enabled, the controller is ACTIVE, the actuator reports Active and the car
is on the path.

z = [e_y m, de_y m/s, e_psi rad, de_psi rad/s, delta rad]:

* ``--source truth`` (default): from ``/plant/truth`` against the run's path (the recording's
  ``path`` metadata, else its ``scenario`` metadata, or ``--scenario``): e_y and e_psi of the
  projection (:func:`hil.truth.project_poses`, the harness's own, on the path by its rule),
  de_y = vx sin e_psi + vy cos e_psi, de_psi = r - vx kappa (what the estimator's yaw-rate row
  measures), delta the true road-wheel angle;
* ``--source estimate``: the controller's estimate of ``/controller/internals`` for the first
  four, the measured SteerAngleMeas for delta (interpolated to tau_k).

W is the per-state box covering the ``--quantile`` of |w| over all recordings' samples pooled,
written as ``[lookahead] w_halfwidth`` with a comment header (the command, the quantile, the
sample count, the per-recording boxes).
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from controller.identify.recording import (
    HarnessRecording,
    RecordingError,
    check_out,
    last_at_or_before,
    read_mcap,
    write_out,
)
from controller.law.lookahead_model import DiscreteLookahead, lookahead_model
from controller.law.path import ReferencePath
from controller.law.path_file import parse_csv
from controller.node.params import ControllerParams, ParamsError, load_params, profile_defaults
from dbc.codec import load_database

STATES = ("e_y", "de_y", "e_psi", "de_psi", "delta")
UNITS = ("m", "m/s", "rad", "rad/s", "rad")
SOURCES = ("truth", "estimate")
DISTURBANCES = ("estimate", "zero")
#: how far the next command may be from one sample after this one [s]
PERIOD_TOLERANCE_S = 0.002


@dataclass(frozen=True)
class ResidualSamples:
    """One-step residuals w (n x 5) with the speed [m/s] of each, from one recording."""

    source: str
    residuals: np.ndarray
    speeds_mps: np.ndarray


def check_quantile(quantile: float) -> None:
    """ValueError naming ``--quantile`` unless it is in (0, 1]."""
    if not 0.0 < quantile <= 1.0:
        raise ValueError(f"--quantile {quantile!r}: want a share in (0, 1]")


def box_from_residuals(residuals: np.ndarray, quantile: float) -> np.ndarray:
    """The per-state half widths covering ``quantile`` of |w| (a box centred at 0)."""
    r = np.asarray(residuals, dtype=float)
    if r.ndim != 2 or r.shape[0] == 0:
        raise ValueError("no residual samples")
    check_quantile(quantile)
    return np.quantile(np.abs(r), quantile, axis=0)


def scenario_path(rec: HarnessRecording, scenario: str | None = None) -> ReferencePath:
    """The reference path of the run: ``scenario``'s (a name or a TOML file), else the
    recording's ``path`` metadata (the CSV the harness stores), else the path of its
    ``scenario`` metadata (recordings made before the path was stored)."""
    meta = rec.metadata.get("path", {})
    if scenario is None and meta.get("csv"):
        try:
            return parse_csv(meta["csv"], source=f"{rec.source} (path metadata)")
        except ValueError as exc:
            raise RecordingError(str(exc)) from None
    # the harness's scenario reader (hil depends on controller, not the reverse: import late)
    from hil.scenario import ScenarioError, load_scenario, scenario_from_dict

    try:
        if scenario is not None:
            return load_scenario(scenario).path
        meta = rec.metadata.get("scenario", {})
        text = meta.get("toml")
        if not text:
            raise RecordingError(f"{rec.source}: no path or scenario metadata; give --scenario")
        return scenario_from_dict(tomllib.loads(text), source=meta.get("source", rec.source),
                                  text=text).path
    except (ScenarioError, tomllib.TOMLDecodeError) as exc:
        raise RecordingError(f"{rec.source}: the scenario's path: {exc}") from None


def _column(rows: list[dict], key: str) -> np.ndarray:
    return np.array([math.nan if r.get(key) is None else float(r[key]) for r in rows])


def truth_states(rec: HarnessRecording, path: ReferencePath
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t, z (n x 5), vx, kappa at the car, usable) from ``/plant/truth``; usable: engaged and
    on the path, by the harness's rule (:func:`hil.truth.on_path`)."""
    # the harness's projection of the truth (hil depends on controller: import late)
    from hil.truth import on_path, project_poses

    tr = rec.truth
    if not tr:
        raise RecordingError(f"{rec.source}: no /plant/truth topic (use --source estimate)")
    p = project_poses(path, tr["x_m"], tr["y_m"], tr["yaw_rad"])
    vx, vy, e_psi = tr["vx_mps"], tr["vy_mps"], p["e_psi_rad"]
    z = np.column_stack([p["e_y_m"], vx * np.sin(e_psi) + vy * np.cos(e_psi), e_psi,
                         tr["yaw_rate_radps"] - vx * p["curvature_1pm"], tr["steer_angle_rad"]])
    engaged = tr.get("engaged", np.ones(vx.size)) > 0.5
    return tr["time_s"], z, vx, p["curvature_1pm"], on_path(path, p["s_m"], p["off_end"]) & engaged


def estimate_states(rec: HarnessRecording
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t, z (n x 5), vx, kappa at the car, usable) from ``/controller/internals`` and the
    measured wheel angle."""
    rows = rec.internals
    if not rows:
        raise RecordingError(f"{rec.source}: no /controller/internals topic")
    t = rec.internals_t_s
    est = np.array([[math.nan] * 4 if r.get("estimate") is None or len(r["estimate"]) < 4
                     else [math.nan if v is None else float(v) for v in r["estimate"][:4]]
                     for r in rows])
    st = rec.steering
    delta = np.interp(t, st.status_t_s, st.status_rad)
    z = np.column_stack([est, delta])
    vx = _column(rows, "speed_mps")
    kappa = _column(rows, "curvature_1pm")
    usable = np.all(np.isfinite(z), axis=1) & np.isfinite(vx) & np.isfinite(kappa)
    return t, z, vx, kappa, usable


def _interp_rows(t: np.ndarray, ts: np.ndarray, values: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t, ts, values[:, j]) for j in range(values.shape[1])])


def _usable_at(t: np.ndarray, ts: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """Both neighbours of each t in ``ts`` usable, and t inside the series."""
    j = np.searchsorted(ts, t, side="right")
    inside = (j > 0) & (j < ts.size)
    j = np.clip(j, 1, ts.size - 1)
    return inside & usable[j - 1] & usable[j]


def one_step_residuals(rec: HarnessRecording, params: ControllerParams, source: str = "truth",
                       disturbance: str = "estimate", path: ReferencePath | None = None
                       ) -> ResidualSamples:
    """The residuals of the module docstring for one recording."""
    if source not in SOURCES:
        raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
    if disturbance not in DISTURBANCES:
        raise ValueError(f"disturbance must be one of {DISTURBANCES}, got {disturbance!r}")
    T = params.lookahead.sample_time_s
    theta = params.actuator.dead_time_s
    grid = params.lookahead.grid
    st = rec.steering
    ct, cu, ce = st.command_t_s, st.command_rad, st.command_enabled
    if ct.size < 2:
        raise RecordingError(f"{rec.source}: fewer than two SteeringCommand frames")
    # stage k: command k in force over [tau_k, tau_k + T]
    nxt = np.abs(np.diff(ct) - T) <= PERIOD_TOLERANCE_S
    k = np.flatnonzero(nxt & ce[:-1] & ce[1:])
    if rec.internals:
        it = rec.internals_t_s
        active = np.array([r.get("mode") == "ACTIVE" for r in rec.internals])
        dist = _column(rec.internals, "disturbance_mps2")
        j = np.clip(np.searchsorted(it, ct, side="left"), 0, it.size - 1)
        j_prev = np.clip(j - 1, 0, it.size - 1)
        j = np.where(np.abs(it[j_prev] - ct) < np.abs(it[j] - ct), j_prev, j)
        matched = np.abs(it[j] - ct) <= T / 2
        ok = matched & active[j]
        k = k[ok[k] & ok[k + 1]]
        d = np.where(np.isfinite(dist[j]), dist[j], 0.0)
    else:  # no internals: d = 0 and the mode not checked
        d = np.zeros(ct.size)
    if disturbance == "zero":
        d = np.zeros(ct.size)
    tau0 = ct[k] + theta
    tau1 = tau0 + T
    # the actuator reports Active at both ends
    keep = (st.status_active[last_at_or_before(st.status_t_s, tau0)]
            & st.status_active[last_at_or_before(st.status_t_s, tau1)])
    if source == "truth":
        ts, z, vx, kappa, usable = truth_states(rec, path or scenario_path(rec))
    else:
        ts, z, vx, kappa, usable = estimate_states(rec)
    keep &= _usable_at(tau0, ts, usable) & _usable_at(tau1, ts, usable)
    k, tau0, tau1 = k[keep], tau0[keep], tau1[keep]
    z0 = _interp_rows(tau0, ts, z)
    z1 = _interp_rows(tau1, ts, z)
    v = np.interp(tau0, ts, vx)
    # the road's yaw rate at the stage's start and end (the model's first-order hold)
    r = v * np.interp(tau0, ts, kappa)
    r_end = np.interp(tau1, ts, vx) * np.interp(tau1, ts, kappa)
    models: dict[float, DiscreteLookahead] = {}
    w = np.empty_like(z0)
    for i in range(k.size):
        vg = grid.nearest(float(v[i]))
        m = models.get(vg)
        if m is None:
            m = lookahead_model(params.vehicle, vg, params.actuator.time_constant_s,
                                params.lookahead.road_yaw_acceleration).discrete(T)
            models[vg] = m
        pred = m.step(z0[i], cu[k[i]], r[i], r_end[i], d[k[i]])
        w[i] = z1[i] - pred
    return ResidualSamples(rec.source, w, v)


def w_toml(box: np.ndarray, quantile: float, samples: list[ResidualSamples], command: str,
           params: ControllerParams, source: str) -> str:
    """``[lookahead] w_halfwidth`` with the comment header of the module docstring."""
    n = sum(s.residuals.shape[0] for s in samples)
    a = params.actuator
    lines = [
        "# W from data: the one-step prediction residual of the tubesteer model",
        f"# command: {command}",
        f"# quantile {quantile} of |z_(k+1) - (Ad z_k + Bu u_k + Br r_k + Br_end r_(k+1) + Bd "
        f"d_k)| per state (z from {source}), {n} samples from {len(samples)} recording(s)",
        f"# model: mass {params.vehicle.mass_kg} kg, actuator dead time {a.dead_time_s} s, lag "
        f"{a.time_constant_s} s, T {params.lookahead.sample_time_s} s, road yaw acceleration "
        f"{'on' if params.lookahead.road_yaw_acceleration else 'off (Br_end = 0)'}",
        "# states: " + ", ".join(f"{s} [{u}]" for s, u in zip(STATES, UNITS, strict=True)),
    ]
    for s in samples:
        if s.residuals.shape[0] == 0:
            lines.append(f"#   {s.source}: no samples")
            continue
        b = box_from_residuals(s.residuals, quantile)
        lines.append(f"#   {s.source}: {s.residuals.shape[0]} samples, box "
                     + "[" + ", ".join(f"{x:.3g}" for x in b) + "]")
    lines += ["[lookahead]",
              "w_halfwidth = [" + ", ".join(f"{x:.6g}" for x in box) + "]", ""]
    return "\n".join(lines)


#: what ``python -m controller identify-w --help`` says the command does
DESCRIPTION = (
    "Measure the residual box W of the tubesteer profile's model from harness recordings "
    "(python -m hil run): the one-step prediction error of the controller's own model over the "
    "cycles in which it steered, per state, at the --quantile asked for. Writes the "
    "[lookahead] w_halfwidth of a controller parameter file, with a comment header saying how "
    "it was made.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recordings", nargs="+", metavar="RECORDING.mcap",
                        help="harness recordings (python -m hil run)")
    parser.add_argument("--out", required=True, metavar="FILE.toml",
                        help="write [lookahead] w_halfwidth here")
    parser.add_argument("--quantile", type=float, default=0.99, metavar="Q",
                        help="share of |residual| the box covers, per state (default 0.99)")
    parser.add_argument("--source", choices=SOURCES, default="truth",
                        help="z from the plant's truth (default) or the controller's estimate")
    parser.add_argument("--config", metavar="FILE.toml", default=None,
                        help="controller parameter file: the model's car and actuator, and "
                             "its [lookahead] (sample time, speed grid, road yaw acceleration) "
                             "whatever its profile: W is the tubesteer model's (default: the "
                             "tubesteer defaults)")
    parser.add_argument("--disturbance", choices=DISTURBANCES, default="estimate",
                        help="d in the prediction: the controller's estimate (default) or 0")
    parser.add_argument("--scenario", metavar="NAME_OR_FILE", default=None,
                        help="the scenario whose path the truth is measured against (default: "
                             "the recording's metadata)")
    parser.add_argument("--dbc", metavar="FILE.dbc", default=None,
                        help="the DBC to decode the frames with (default: the project's)")


def command_line(recordings: Sequence[str], out: str, quantile: float, source: str, *,
                 config: str | None = None, scenario: str | None = None, dbc: str | None = None,
                 disturbance: str = "estimate") -> str:
    """The ``python -m controller identify-w`` command with these arguments, for the header."""
    parts = ["python", "-m", "controller", "identify-w", *recordings, "--out", out,
             "--quantile", str(quantile), "--source", source]
    for flag, value in (("--config", config), ("--scenario", scenario), ("--dbc", dbc)):
        if value:
            parts += [flag, value]
    if disturbance != "estimate":
        parts += ["--disturbance", disturbance]
    return shlex.join(parts)


def identify(recordings: list[str], params: ControllerParams, quantile: float, source: str,
             disturbance: str = "estimate", scenario: str | None = None,
             dbc: str | None = None) -> tuple[np.ndarray, list[ResidualSamples]]:
    """(box, per-recording residuals) of ``recordings``."""
    db = load_database(dbc) if dbc else load_database()
    samples = []
    for p in recordings:
        rec = read_mcap(p, db)
        path = scenario_path(rec, scenario) if source == "truth" else None
        samples.append(one_step_residuals(rec, params, source, disturbance, path))
    pooled = np.vstack([s.residuals for s in samples])
    if pooled.shape[0] == 0:
        raise RecordingError("no usable cycles in the recordings (enabled, ACTIVE, on the path)")
    return box_from_residuals(pooled, quantile), samples


def main(args: argparse.Namespace) -> int:
    try:
        check_quantile(args.quantile)
        check_out(args.out)
        params = load_params(args.config) if args.config else profile_defaults("tubesteer")
        box, samples = identify(args.recordings, params, args.quantile, args.source,
                                args.disturbance, args.scenario, args.dbc)
    except (RecordingError, ParamsError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    command = command_line(args.recordings, args.out, args.quantile, args.source,
                           config=args.config, scenario=args.scenario, dbc=args.dbc,
                           disturbance=args.disturbance)
    if not write_out(args.out, w_toml(box, args.quantile, samples, command, params,
                                      args.source)):
        return 2
    n = sum(s.residuals.shape[0] for s in samples)
    print(f"W ({args.quantile} quantile of |w|, {n} samples from {len(samples)} recording(s)): "
          + ", ".join(f"{s} {x:.3g} {u}" for s, x, u in zip(STATES, box, UNITS, strict=True))
          + f" -> {args.out}")
    return 0
