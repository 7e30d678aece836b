"""``python -m controller identify-actuator``: the steering actuator's dead time and lag, from
bus frames.

    python -m controller identify-actuator RECORDING... --out a.toml [--dbc FILE]
                                           [--max-dead-time S] [--dead-time-step S] [--fit-offset]

Model (the controller's, :mod:`controller.law.actuator_model`): the road-wheel angle follows the
command of ``dead_time_s`` ago through a first-order lag,

    d(delta)/dt = (u(t - theta) - delta) / tau,

u the SteerAngleCmd of the last SteeringCommand frame sent (held between frames), delta the
SteerAngleMeas of the SteeringStatus frames. Only bus frames are read (any log python-can reads,
a real car's included), and only while the actuator follows: the enabled commands
(SteerEnable = 1) with the status reporting ActuatorState = Active. theta is therefore the whole
delay from the command frame's time stamp to the measurement frame's (bus, EPS, sensor).

Fit: for each theta on a grid (0 to ``--max-dead-time`` in ``--dead-time-step``), the lag is
simulated exactly on a 1 ms grid from the measured angle at the segment's start (plus theta) and
compared with every measurement from max theta after the segment's start on (the same samples for
every candidate); tau is chosen on a log grid, then refined by a bounded scalar least-squares fit
around the best pairs. The pair of least RMS wins. Output: ``[actuator] dead_time_s``,
``time_constant_s`` as a controller parameter file (``--config`` of the controller and the
harness), with the command, the fit's RMS and its sample count in a comment header.
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.signal import lfilter

from controller.identify.recording import (
    RecordingError,
    SteeringFrames,
    add_log_arguments,
    check_out,
    last_at_or_before,
    read_bus,
    write_out,
)
from dbc.codec import load_database

#: simulation step of the lag [s]
SIM_STEP_S = 0.001
#: coarse grid of lag time constants [s] (refined by a scalar fit)
TAU_GRID_S = np.geomspace(0.002, 1.0, 28)
#: a segment must hold at least this much scored data [s] (after max theta)
MIN_SCORED_S = 0.5


@dataclass(frozen=True)
class Segment:
    """One stretch in which the actuator follows the commands: all commands (the fit takes the
    one in force at t - theta) and the measurements in [t0, t1]."""

    t0_s: float
    t1_s: float
    command_t_s: np.ndarray
    command_rad: np.ndarray
    status_t_s: np.ndarray
    status_rad: np.ndarray


@dataclass(frozen=True)
class ActuatorFit:
    dead_time_s: float
    time_constant_s: float
    rms_rad: float
    offset_rad: float
    samples: int
    segments: int
    #: RMS of the command itself as the prediction of the angle (no dynamics), for scale
    rms_static_rad: float


def following_segments(frames: SteeringFrames, min_duration_s: float) -> list[Segment]:
    """The stretches of ``frames`` in which the actuator follows (module docstring), each at
    least ``min_duration_s`` long. A status frame counts if its ActuatorState is Active and the
    command in force at its time is enabled; a gap of more than 2.5 command periods (or 2.5
    status periods) ends a stretch."""
    ct, cu, ce = frames.command_t_s, frames.command_rad, frames.command_enabled
    st, su = frames.status_t_s, frames.status_rad
    if ct.size < 2 or st.size < 2:
        return []
    c_period = float(np.median(np.diff(ct)))
    s_period = float(np.median(np.diff(st)))
    in_force = last_at_or_before(ct, st)
    # the command in force must be enabled and recent (no hole in the command stream)
    age = st - ct[in_force]
    usable = (st >= ct[0]) & ce[in_force] & frames.status_active & (age <= 2.5 * c_period)
    segments: list[Segment] = []
    start = None
    for i in range(st.size + 1):
        ok = i < st.size and usable[i] and (
            start is None or st[i] - st[i - 1] <= 2.5 * s_period)
        if ok and start is None:
            start = i
            continue
        if ok:
            continue
        if start is not None:
            stop = i  # exclusive
            t0, t1 = float(st[start]), float(st[stop - 1])
            if t1 - t0 >= min_duration_s:
                sel = slice(start, stop)
                segments.append(Segment(t0, t1, ct, cu, st[sel].copy(), su[sel].copy()))
            start = None
            if i < st.size and usable[i]:
                start = i
    return segments


def _inputs(seg: Segment, theta_s: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(grid times, command in force at the actuator on the grid, measured angle at the first
    grid time) for a simulation from t0 + theta to t1."""
    t_start = seg.t0_s + theta_s
    n = max(math.floor((seg.t1_s - t_start) / SIM_STEP_S) + 2, 2)
    tg = t_start + SIM_STEP_S * np.arange(n)
    # a command is in force from its time stamp on, to a microsecond: a log in Unix time has
    # its stamps quantised to a quarter of one (float64 at 1.8e9 s)
    u = seg.command_rad[last_at_or_before(seg.command_t_s, tg - theta_s + 1e-6)]
    d0 = float(np.interp(t_start, seg.status_t_s, seg.status_rad))
    return tg, u, d0


def simulate_lag(u: np.ndarray, d0: float, tau_s: float, step_s: float = SIM_STEP_S
                 ) -> np.ndarray:
    """delta on the grid of ``u`` (u held over each step) from delta = ``d0``: exact lag."""
    a = math.exp(-step_s / tau_s)
    y, _ = lfilter([1.0 - a], [1.0, -a], u[:-1], zi=[a * d0])
    return np.concatenate([[d0], y])


class _Problem:
    """The scored samples of all segments and the fit's residual for a candidate pair."""

    def __init__(self, segments: list[Segment], max_dead_time_s: float,
                 fit_offset: bool) -> None:
        self.segments = segments
        self.fit_offset = fit_offset
        self.masks = [seg.status_t_s >= seg.t0_s + max_dead_time_s for seg in segments]
        self.samples = int(sum(m.sum() for m in self.masks))
        self._cache: dict[float, list[tuple[np.ndarray, np.ndarray, float]]] = {}

    def inputs(self, theta_s: float) -> list[tuple[np.ndarray, np.ndarray, float]]:
        key = round(theta_s, 9)
        if key not in self._cache:
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[key] = [_inputs(seg, theta_s) for seg in self.segments]
        return self._cache[key]

    def residuals(self, theta_s: float, tau_s: float) -> np.ndarray:
        out = []
        for seg, mask, (tg, u, d0) in zip(self.segments, self.masks, self.inputs(theta_s),
                                          strict=True):
            sim = simulate_lag(u, d0, tau_s)
            t = seg.status_t_s[mask]
            out.append(seg.status_rad[mask] - np.interp(t, tg, sim))
        return np.concatenate(out)

    def cost(self, theta_s: float, tau_s: float) -> tuple[float, float]:
        """(RMS [rad], offset [rad]) of the pair."""
        r = self.residuals(theta_s, tau_s)
        b = float(np.mean(r)) if self.fit_offset else 0.0
        return float(np.sqrt(np.mean((r - b) ** 2))), b


def check_dead_time_grid(max_dead_time_s: float, dead_time_step_s: float) -> None:
    """ValueError naming the flag unless 0 < step <= max <= 1 s (both finite)."""
    if not (math.isfinite(max_dead_time_s) and 0.0 < max_dead_time_s <= 1.0):
        raise ValueError(f"--max-dead-time {max_dead_time_s}: want a dead time in (0, 1] s")
    if not (math.isfinite(dead_time_step_s) and 0.0 < dead_time_step_s <= max_dead_time_s):
        raise ValueError(f"--dead-time-step {dead_time_step_s}: want a step in "
                         f"(0, --max-dead-time = {max_dead_time_s}] s")


def fit_actuator(frames: list[SteeringFrames], max_dead_time_s: float = 0.3,
                 dead_time_step_s: float = 0.002, fit_offset: bool = False) -> ActuatorFit:
    """The dead time and lag of least RMS over the following stretches of ``frames``."""
    check_dead_time_grid(max_dead_time_s, dead_time_step_s)
    segments = [seg for f in frames
                for seg in following_segments(f, max_dead_time_s + MIN_SCORED_S)]
    if not segments:
        raise RecordingError("no stretch in which the actuator follows the commands (enabled "
                             f"SteeringCommand, Active SteeringStatus) for at least "
                             f"{max_dead_time_s + MIN_SCORED_S:.2f} s")
    problem = _Problem(segments, max_dead_time_s, fit_offset)
    thetas = np.arange(0.0, max_dead_time_s + 1e-9, dead_time_step_s)
    costs = np.empty((thetas.size, TAU_GRID_S.size))
    for i, theta in enumerate(thetas):
        for j, tau in enumerate(TAU_GRID_S):
            costs[i, j] = problem.cost(float(theta), float(tau))[0]
    i_best, _ = np.unravel_index(int(np.argmin(costs)), costs.shape)
    best = (math.inf, 0.0, 0.0, 0.0)
    log_grid = np.log(TAU_GRID_S)
    for i in range(max(i_best - 3, 0), min(i_best + 4, thetas.size)):
        theta = float(thetas[i])
        j = int(np.argmin(costs[i]))
        lo, hi = log_grid[max(j - 1, 0)], log_grid[min(j + 1, TAU_GRID_S.size - 1)]
        res = minimize_scalar(lambda lt, th=theta: problem.cost(th, math.exp(lt))[0],
                              bounds=(lo, hi), method="bounded",
                              options={"xatol": 1e-4})
        tau = math.exp(float(res.x))
        rms, offset = problem.cost(theta, tau)
        if rms < best[0]:
            best = (rms, theta, tau, offset)
    rms, theta, tau, offset = best
    static = np.concatenate([
        seg.status_rad[m] - seg.command_rad[last_at_or_before(seg.command_t_s, seg.status_t_s[m])]
        for seg, m in zip(segments, problem.masks, strict=True)])
    return ActuatorFit(theta, tau, rms, offset, problem.samples, len(segments),
                       float(np.sqrt(np.mean(static**2))))


def actuator_toml(fit: ActuatorFit, command: str) -> str:
    """The fit as a controller parameter file (``[actuator]``), with a comment header."""
    lines = [
        "# Steering actuator identified from bus frames (SteeringCommand against SteeringStatus)",
        f"# command: {command}",
        f"# fit RMS {fit.rms_rad:.3g} rad (the command alone: {fit.rms_static_rad:.3g} rad) "
        f"over {fit.samples} SteeringStatus samples in {fit.segments} stretch(es)",
    ]
    if fit.offset_rad:
        lines.append(f"# measured angle offset {fit.offset_rad:.3g} rad (fitted, not applied)")
    lines += ["[actuator]",
              f"dead_time_s = {fit.dead_time_s:.4f}",
              f"time_constant_s = {fit.time_constant_s:.4f}", ""]
    return "\n".join(lines)


#: what ``python -m controller identify-actuator --help`` says the command does
DESCRIPTION = (
    "Fit the steering actuator's dead time and first-order lag to bus frames: SteeringCommand "
    "(the angle asked for) against SteeringStatus (the angle measured), over the stretches in "
    "which the actuator follows enabled commands. Reads any log python-can reads, a real car's "
    "included, and writes the [actuator] table of a controller parameter file.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_log_arguments(parser, "[actuator] dead_time_s, time_constant_s")
    parser.add_argument("--max-dead-time", type=float, default=0.3, metavar="S",
                        help="largest dead time tried [s] (default 0.3)")
    parser.add_argument("--dead-time-step", type=float, default=0.002, metavar="S",
                        help="dead-time grid step [s] (default 0.002)")
    parser.add_argument("--fit-offset", action="store_true",
                        help="also fit a constant offset of the measured angle")


def command_line(args: argparse.Namespace) -> str:
    parts = ["python", "-m", "controller", "identify-actuator", *args.recordings,
             "--out", args.out]
    if args.dbc:
        parts += ["--dbc", args.dbc]
    if args.max_dead_time != 0.3:
        parts += ["--max-dead-time", str(args.max_dead_time)]
    if args.dead_time_step != 0.002:
        parts += ["--dead-time-step", str(args.dead_time_step)]
    if args.fit_offset:
        parts.append("--fit-offset")
    return shlex.join(parts)


def main(args: argparse.Namespace) -> int:
    try:
        check_dead_time_grid(args.max_dead_time, args.dead_time_step)
        check_out(args.out)
        db = load_database(args.dbc) if args.dbc else load_database()
        frames = [read_bus(p, db) for p in args.recordings]
        fit = fit_actuator(frames, args.max_dead_time, args.dead_time_step, args.fit_offset)
    except (RecordingError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not write_out(args.out, actuator_toml(fit, command_line(args))):
        return 2
    print(f"dead time {fit.dead_time_s * 1e3:.1f} ms, lag {fit.time_constant_s * 1e3:.1f} ms, "
          f"fit RMS {fit.rms_rad:.2e} rad over {fit.samples} samples in {fit.segments} "
          f"stretch(es) -> {args.out}")
    return 0
