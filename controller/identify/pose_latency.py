"""``python -m controller identify-pose-latency``: how long before its arrival the localisation
took its pose, from bus frames.

    python -m controller identify-pose-latency RECORDING... --out p.toml [--dbc FILE]
                                               [--max-latency 0.2] [--step S] [--window S]

Model: a PoseHeading frame stamped t holds the heading the car had at t - L; VehicleDynamics'
YawRate is the car's yaw rate when its frame is stamped (the controller takes it so: L is the
pose's latency against the car's own sensors, which is what ``[estimator] pose_latency_s``
means). Over a window from pose i to the pose about ``--window`` later, j, the heading's change
is the yaw rate's integral over the same window moved back by L,

    psi_j - psi_i = (1 + k) * integral of r from t_i - L to t_j - L + b (t_j - t_i) + noise,

k the gyro's scale error and b its bias, fitted by linear least squares per recording for each
L on a grid (0 to ``--max-latency`` in ``--step``); the L of least squared residual wins,
refined by a parabola through it and its neighbours (the node's online estimate,
:mod:`controller.law.pose_latency_estimate`, is the same fit with forgetting). Only the yaw
rate's changes tell L apart (at a constant yaw rate every L fits alike): its one-sigma
uncertainty is how far from it the squared residual grows by the residual's variance, and a
recording that leaves it above ``MAX_SIGMA_S`` is refused: drive lane changes or curves.
Poses reported invalid (PoseStatus 0) and windows with a gap in the frames are left out.

Output: ``[estimator] pose_latency_s`` as a controller parameter file, with the command, the
uncertainty and the fit in a comment header.
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from dataclasses import dataclass

import numpy as np

from controller.identify.recording import (
    RecordingError,
    add_log_arguments,
    check_out,
    read_signals,
    write_out,
)
from controller.law.estimator_params import MAX_POSE_LATENCY_S
from controller.law.pose_latency_estimate import (
    PoseLatencyEstimateConfig,
    latency_sigma,
    refined_minimum,
)
from dbc.codec import VehicleDatabase, load_database

SIGNALS = {"VehicleDynamics": ("YawRate",), "PoseHeading": ("PoseHeading", "PoseStatus")}
#: the default longest latency tried [s]: the tubesteer node's estimate's (a belief beyond
#: its candidates is refused)
MAX_LATENCY_S = PoseLatencyEstimateConfig().max_latency_s
#: frames of one message closer than this [s] are copies of one frame
COPY_S = 0.002
#: PoseHeading.PoseStatus of a pose the localisation does not vouch for
POSE_INVALID = 0
#: the largest one-sigma uncertainty [s] of a latency that is written out
MAX_SIGMA_S = 0.01
#: a gap between frames longer than this many of their median spacing ends the windows there
GAP_FACTOR = 3.0


@dataclass(frozen=True)
class Headings:
    """One recording's frames: the yaw rate's integral at the VehicleDynamics stamps [s, rad]
    and the valid poses' stamps and unwrapped headings [s, rad]."""

    source: str
    gyro_t_s: np.ndarray
    yaw_integral_rad: np.ndarray
    pose_t_s: np.ndarray
    heading_rad: np.ndarray


@dataclass(frozen=True)
class LatencyFit:
    """The fit: the latency and its one-sigma uncertainty [s], the RMS of the heading changes'
    residual there and at L = 0 [rad], how many windows it used, and the squared residual
    at each latency of the grid."""

    latency_s: float
    sigma_s: float
    rms_rad: float
    rms_at_zero_rad: float
    windows: int
    grid_s: np.ndarray
    cost: np.ndarray


def read_headings(path: str, db: VehicleDatabase | None = None) -> Headings:
    """The yaw rate and the pose headings of any log python-can reads."""
    frames = read_signals(path, SIGNALS, db)
    # a frame logged twice (two channels, a transmit echo) is one frame
    dyn, pose = (_one_per_stamp(frames[m], path, m) for m in ("VehicleDynamics", "PoseHeading"))
    t, r = dyn[:, 0], dyn[:, 1]
    integral = np.concatenate(([0.0], np.cumsum(0.5 * (r[1:] + r[:-1]) * np.diff(t))))
    valid = pose[:, 2] != POSE_INVALID
    return Headings(path, t, integral, pose[valid, 0], np.unwrap(pose[valid, 1]))


def _one_per_stamp(rows: np.ndarray, path: str, message: str) -> np.ndarray:
    """``rows`` (time-sorted, the stamp first) without the copies of a frame: a row within
    ``COPY_S`` of the one kept before it (two channels, a transmit echo; the DBC's cycle times
    are 10 ms and more). RecordingError unless at least two are left."""
    keep = np.zeros(len(rows), dtype=bool)
    last = -np.inf
    for k, t in enumerate(rows[:, 0]):
        if t - last >= COPY_S:
            keep[k] = True
            last = t
    if keep.sum() < 2:
        raise RecordingError(f"{path}: needs {message} frames at two times or more, found "
                             f"{int(keep.sum())}")
    return rows[keep]


def _windows(h: Headings, window_s: float, max_latency_s: float) -> tuple[np.ndarray,
                                                                         np.ndarray]:
    """Index pairs (i, j) of poses about ``window_s`` apart, the frames without a gap between
    t_i - ``max_latency_s`` and t_j."""
    t = h.pose_t_s
    if t.size < 3 or h.gyro_t_s.size < 3:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    pose_period = float(np.median(np.diff(t)))
    m = max(1, round(window_s / pose_period))
    i = np.arange(t.size - m)
    j = i + m
    ok = t[j] - t[i] <= (m + 0.5) * pose_period  # no pose missing in between
    ok &= (t[i] - max_latency_s >= h.gyro_t_s[0]) & (t[j] <= h.gyro_t_s[-1])
    gaps = np.diff(h.gyro_t_s) > GAP_FACTOR * float(np.median(np.diff(h.gyro_t_s)))
    gaps_before = np.concatenate(([0], np.cumsum(gaps)))  # gaps ending at or before a frame
    first = np.searchsorted(h.gyro_t_s, t[i] - max_latency_s, side="right")
    last = np.searchsorted(h.gyro_t_s, t[j], side="left")
    ok &= gaps_before[np.minimum(last, gaps_before.size - 1)] == gaps_before[
        np.maximum(first - 1, 0)]
    return i[ok], j[ok]


def check_grid(max_latency_s: float, step_s: float, window_s: float) -> None:
    """ValueError naming the flag unless the grid and the window are usable."""
    if not (math.isfinite(max_latency_s) and 0.0 < max_latency_s <= MAX_POSE_LATENCY_S):
        raise ValueError(f"--max-latency must be in (0, {MAX_POSE_LATENCY_S}] s, got "
                         f"{max_latency_s!r}")
    if not (math.isfinite(step_s) and 0.0 < step_s <= max_latency_s / 4):
        raise ValueError(f"--step must be > 0 and at most a quarter of --max-latency, got "
                         f"{step_s!r}")
    if not (math.isfinite(window_s) and 0.05 <= window_s <= 5.0):
        raise ValueError(f"--window must be in [0.05, 5] s, got {window_s!r}")


def fit_pose_latency(recordings: list[Headings], max_latency_s: float = MAX_LATENCY_S,
                     step_s: float = 0.002, window_s: float = 0.5) -> LatencyFit:
    """The latency of least squared residual (see the module docstring); RecordingError if
    the recordings hold too few windows or leave it uncertain by more than MAX_SIGMA_S."""
    check_grid(max_latency_s, step_s, window_s)
    grid = step_s * np.arange(math.floor(max_latency_s / step_s + 1e-9) + 1)
    cost = np.zeros(grid.size)
    windows = 0
    used = 0
    for h in recordings:
        i, j = _windows(h, window_s, max_latency_s)
        if i.size < 10:
            continue
        costs = np.zeros(grid.size)
        t_i, t_j = h.pose_t_s[i], h.pose_t_s[j]
        turned = h.heading_rad[j] - h.heading_rad[i]
        for n, latency in enumerate(grid):
            integral = (np.interp(t_j - latency, h.gyro_t_s, h.yaw_integral_rad)
                        - np.interp(t_i - latency, h.gyro_t_s, h.yaw_integral_rad))
            design = np.column_stack((integral, t_j - t_i))
            _, residual, rank, _ = np.linalg.lstsq(design, turned, rcond=None)
            if rank < 2 or residual.size == 0:
                break  # the heading does not change against the yaw rate: a car standing still
            costs[n] = float(residual[0])
        else:
            cost += costs
            windows += i.size
            used += 1
    if windows < 10:
        raise RecordingError("needs at least 10 windows of poses and VehicleDynamics frames "
                             f"{window_s:g} s long without a gap, in which the heading changes "
                             f"with the yaw rate, found {windows}")
    best = int(np.argmin(cost))
    latency = refined_minimum(grid, cost, best)
    # The windows overlap, but their residual is mostly the noise of the headings at their two
    # ends, which two windows share at most one of: taken as independent (on the emulator, 6
    # seeds at 60 ms: spread 1.2-1.6 ms, this sigma 1.8-2.8 ms)
    sigma = latency_sigma(grid, cost, best, cost[best] / max(windows - 2 * used, 1))
    fit = LatencyFit(latency, sigma, math.sqrt(cost[best] / windows),
                     math.sqrt(cost[0] / windows), windows, grid, cost)
    if not sigma <= MAX_SIGMA_S:
        raise RecordingError(f"the latency is uncertain by {sigma * 1e3:.0f} ms (best "
                             f"{latency * 1e3:.0f} ms): the yaw rate changes too little in "
                             "these recordings; drive lane changes or curves")
    return fit


def latency_toml(fit: LatencyFit, command: str, recordings: int) -> str:
    """The fit as a controller parameter file (``[estimator]``), with a comment header."""
    return "\n".join([
        "# Pose latency identified from bus frames (PoseHeading against VehicleDynamics' "
        "YawRate)",
        f"# command: {command}",
        f"# {fit.latency_s * 1e3:.1f} ms, one sigma {fit.sigma_s * 1e3:.1f} ms, over "
        f"{fit.windows} windows in {recordings} recording(s); heading change residual RMS "
        f"{fit.rms_rad:.3g} rad (with no latency: {fit.rms_at_zero_rad:.3g} rad)",
        "[estimator]",
        f"pose_latency_s = {fit.latency_s:.4f}", ""])


#: what ``python -m controller identify-pose-latency --help`` says the command does
DESCRIPTION = (
    "Fit the localisation's latency, how long before its frame the pose was taken, to bus "
    "frames: the PoseHeading's changes against the integral of VehicleDynamics' YawRate. "
    "Reads any log python-can reads, a real car's included, and writes the [estimator] "
    "pose_latency_s of a controller parameter file.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_log_arguments(parser, "[estimator] pose_latency_s")
    parser.add_argument("--max-latency", type=float, default=MAX_LATENCY_S, metavar="S",
                        help=f"largest latency tried [s] (default {MAX_LATENCY_S:g}, the "
                             "longest the tubesteer node's estimate considers)")
    parser.add_argument("--step", type=float, default=0.002, metavar="S",
                        help="latency grid step [s] (default 0.002)")
    parser.add_argument("--window", type=float, default=0.5, metavar="S",
                        help="the heading's change is compared over windows this long [s] "
                             "(default 0.5)")


def command_line(args: argparse.Namespace) -> str:
    parts = ["python", "-m", "controller", "identify-pose-latency", *args.recordings,
             "--out", args.out]
    if args.dbc:
        parts += ["--dbc", args.dbc]
    for flag, value, default in (("--max-latency", args.max_latency, MAX_LATENCY_S),
                                 ("--step", args.step, 0.002),
                                 ("--window", args.window, 0.5)):
        if value != default:
            parts += [flag, str(value)]
    return shlex.join(parts)


def main(args: argparse.Namespace) -> int:
    try:
        check_grid(args.max_latency, args.step, args.window)
        check_out(args.out)
        db = load_database(args.dbc) if args.dbc else load_database()
        headings = [read_headings(p, db) for p in args.recordings]
        fit = fit_pose_latency(headings, args.max_latency, args.step, args.window)
    except (RecordingError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not write_out(args.out, latency_toml(fit, command_line(args), len(headings))):
        return 2
    print(f"pose latency {fit.latency_s * 1e3:.1f} ms (one sigma {fit.sigma_s * 1e3:.1f} ms) "
          f"over {fit.windows} windows -> {args.out}")
    return 0
