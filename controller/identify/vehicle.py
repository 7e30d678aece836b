"""``python -m controller identify-vehicle``: the car's cornering stiffnesses and yaw inertia,
from bus frames.

    python -m controller identify-vehicle RECORDING... --out v.toml [--config FILE.toml]
                                          [--dbc FILE] [--hold-inertia]
                                          [--max-lat-accel A] [--min-speed V]

Model: the controller's single-track car (:class:`controller.law.model.VehicleParams`, Rajamani
ch. 2) in the body's lateral velocity vy [m/s] and yaw rate r [rad/s], driven by the road-wheel
angle delta [rad] at the speed vx [m/s]:

    m (dvy/dt + vx r) = Fyf + Fyr + m g_y,      Iz dr/dt = lf Fyf - lr Fyr,
    alpha_f = delta - atan((vy + lf r) / vx),   alpha_r = atan((lr r - vy) / vx),

each axle's force the brush tyre of the controller's tyre forecast
(:mod:`controller.law.tyre_saturation`): F = F_lin (1 - |u| + u^2 / 3), F_lin = 2 C alpha,
u = F_lin / (3 mu Fz), Fz the axle's static load. g_y [m/s^2] is the gravity a bank puts in the
road plane (a constant per stretch). Measured, on every VehicleDynamics frame: r (YawRate) and
the accelerometer's lateral specific force (Fyf + Fyr) / m (LatAccel); delta is
SteeringStatus.SteerAngleMeas interpolated to the frame's time and vx is VehicleSpeed. Whoever
steers, the driver or the controller, the frames are the same.

The angle is an input of the model, so its sensor's noise would bias the fit low (errors in
variables: on the emulator, the rear stiffness 3-6 % low); it is smoothed with a zero-phase
low-pass (4th-order Butterworth at :data:`STEER_FILTER_HZ`, forwards and backwards), far above
what a road wheel does (an EPS's lag of 80 ms is 2 Hz).

Held, from ``--config`` (the tubesteer defaults without one): the mass and the distances of the
axles from the centre of gravity, what a scale gives. Fitted: the stiffness per tyre of each
axle, Cf and Cr [N/rad], what the controller's linear model means by one (the tyres' slope at
zero slip), and, unless ``--hold-inertia``, the yaw inertia Iz [kg m^2]. The friction mu of
both axles is fitted too, as a nuisance: a tyre's force grows slower than its slip long before
it slides (at a third of the friction used, by about a tenth), and a linear tyre fitted to such
a drive reads the stiffness that much low.

Samples: stretches of at least :data:`MIN_STRETCH_S` in which the speed is at least
``--min-speed`` and |LatAccel| at most ``--max-lat-accel`` (3 m/s^2 by default: below the range
in which a real tyre leaves the brush model's curve), no frame missing.

Fit: output error. Each stretch is simulated from its first sample (RK4 over each frame
spacing), its initial vy and r and its g_y parameters of its own; the nonlinear least squares
(:func:`scipy.optimize.least_squares`, the Jacobian's sparsity given) runs over the logarithms of
the car's parameters, 1 / mu (0: linear tyres) and those. Each output's residual is divided by
its RMS at a first fit, then fitted again (the two outputs weighed by their own residual, not by
their units). A parameter's standard error comes from the Jacobian at the optimum (white
residuals assumed: a lower bound where the model misses); a fit that leaves one worse than
:data:`MAX_RELATIVE_ERROR` is refused, with what to drive.

Output: the ``[vehicle]`` table of a controller parameter file (the held values as given), with
the command, the fit's RMS per output, the standard errors and the friction in a comment header.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import shlex
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import tomli_w
from scipy.optimize import least_squares
from scipy.signal import butter, sosfiltfilt

from controller.identify.recording import DrivingFrames, RecordingError, read_driving
from controller.law.model import G_MPS2, VehicleParams
from controller.node.params import ParamsError, load_params, profile_defaults
from dbc.codec import load_database

#: the shortest stretch the fit takes [s]
MIN_STRETCH_S = 2.0
#: the cut-off of the zero-phase low-pass the measured angle is smoothed with [Hz]
STEER_FILTER_HZ = 5.0
#: a fitted parameter's largest relative standard error
MAX_RELATIVE_ERROR = 0.2
#: the parameters of each stretch of its own: initial vy, initial r, g_y
_PER_STRETCH = 3


@dataclass(frozen=True)
class Stretch:
    """Samples of one stretch: times [s], speed [m/s], road-wheel angle [rad], and the
    measured yaw rate [rad/s] and lateral specific force [m/s^2]."""

    source: str
    t_s: np.ndarray
    speed_mps: np.ndarray
    steer_rad: np.ndarray
    yaw_rate_radps: np.ndarray
    lat_accel_mps2: np.ndarray


@dataclass(frozen=True)
class VehicleFit:
    """The fitted car (the held fields as given), each fitted parameter's relative standard
    error (name -> fraction), the RMS of each output's residual, and the samples used."""

    vehicle: VehicleParams
    relative_errors: dict[str, float]
    rms_yaw_rate_radps: float
    rms_lat_accel_mps2: float
    samples: int
    stretches: int
    #: the brush tyres' friction the fit found (a nuisance parameter; inf: linear tyres)
    friction: float


def stretches(frames: DrivingFrames, min_speed_mps: float, max_lat_accel_mps2: float,
              min_duration_s: float = MIN_STRETCH_S) -> list[Stretch]:
    """The stretches of ``frames`` the fit takes (module docstring): consecutive VehicleDynamics
    frames at least ``min_speed_mps`` fast with |LatAccel| <= ``max_lat_accel_mps2`` and a
    SteeringStatus frame within 2.5 of its periods, ``min_duration_s`` long or more; a gap of
    more than 2.5 frame periods ends a stretch. The angle is interpolated to the frames' times
    and smoothed (:data:`STEER_FILTER_HZ`, the module docstring)."""
    t = frames.dynamics_t_s
    st = frames.steering.status_t_s
    if t.size < 2 or st.size < 2:
        return []
    period = float(np.median(np.diff(t)))
    s_period = float(np.median(np.diff(st)))
    nearest = np.minimum(np.searchsorted(st, t), st.size - 1)
    gap = np.minimum(np.abs(st[nearest] - t), np.abs(st[np.maximum(nearest - 1, 0)] - t))
    ok = ((frames.speed_mps >= min_speed_mps) & (np.abs(frames.lat_accel_mps2)
                                                  <= max_lat_accel_mps2)
          & (gap <= 2.5 * s_period) & (t >= st[0]) & (t <= st[-1]))
    joined = np.concatenate(([False], np.diff(t) <= 2.5 * period))
    out: list[Stretch] = []
    start = None
    for i in range(t.size + 1):
        if i < t.size and ok[i] and (start is None or joined[i]):
            start = i if start is None else start
            continue
        if start is not None and t[i - 1] - t[start] >= min_duration_s:
            sel = slice(start, i)
            steer = np.interp(t[sel], st, frames.steering.status_rad)
            smooth = butter(4, STEER_FILTER_HZ, fs=1.0 / period, output="sos")
            out.append(Stretch(frames.source, t[sel], frames.speed_mps[sel],
                               sosfiltfilt(smooth, steer), frames.yaw_rate_radps[sel],
                               frames.lat_accel_mps2[sel]))
        start = i if i < t.size and ok[i] else None
    return out


def simulate(stretch: Stretch, car: VehicleParams, inverse_friction: float,
             initial: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The model's yaw rate [rad/s] and lateral specific force [m/s^2] on the stretch's
    samples, from ``initial`` = (vy [m/s], r [rad/s], g_y [m/s^2]), the tyres brush tyres of
    the car's stiffness whose friction is 1 / ``inverse_friction`` (0: linear tyres). RK4 over
    each frame spacing, the angle and the speed linear between the samples."""
    m, iz = car.mass_kg, car.yaw_inertia_kgm2
    lf, lr = car.cg_to_front_m, car.cg_to_rear_m
    cf, cr = 2.0 * car.cornering_stiffness_front_npr, 2.0 * car.cornering_stiffness_rear_npr
    weight = m * G_MPS2 / car.wheelbase_m
    # the saturation of each axle per newton of its linear force: 1 / (3 mu Fz)
    sat_f, sat_r = inverse_friction / (3.0 * weight * lr), inverse_friction / (3.0 * weight * lf)
    vy, r, g_y = initial

    def forces(vy: float, r: float, delta: float, vx: float) -> tuple[float, float]:
        return (_brush(cf * (delta - math.atan((vy + lf * r) / vx)), sat_f),
                _brush(cr * math.atan((lr * r - vy) / vx), sat_r))

    def rates(vy: float, r: float, delta: float, vx: float) -> tuple[float, float]:
        fyf, fyr = forces(vy, r, delta, vx)
        return (fyf + fyr) / m - vx * r + g_y, (lf * fyf - lr * fyr) / iz

    t = stretch.t_s.tolist()
    delta = stretch.steer_rad.tolist()
    speed = stretch.speed_mps.tolist()
    yaw = np.empty(len(t))
    lat = np.empty(len(t))
    fyf, fyr = forces(vy, r, delta[0], speed[0])
    yaw[0], lat[0] = r, (fyf + fyr) / m
    for k in range(len(t) - 1):
        h = t[k + 1] - t[k]
        d0, d1 = delta[k], delta[k + 1]
        v0, v1 = speed[k], speed[k + 1]
        dm, vm = 0.5 * (d0 + d1), 0.5 * (v0 + v1)
        a1, b1 = rates(vy, r, d0, v0)
        a2, b2 = rates(vy + 0.5 * h * a1, r + 0.5 * h * b1, dm, vm)
        a3, b3 = rates(vy + 0.5 * h * a2, r + 0.5 * h * b2, dm, vm)
        a4, b4 = rates(vy + h * a3, r + h * b3, d1, v1)
        vy += h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        r += h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        fyf, fyr = forces(vy, r, d1, v1)
        yaw[k + 1], lat[k + 1] = r, (fyf + fyr) / m
    return yaw, lat


def _brush(linear_n: float, saturation_per_n: float) -> float:
    """The brush tyre's force [N] for the linear tyre's ``linear_n`` (C alpha) and
    1 / (3 mu Fz) ``saturation_per_n``: F_lin (1 - |u| + u^2 / 3), u = F_lin / (3 mu Fz), and
    mu Fz once |u| reaches 1 (as :mod:`controller.law.tyre_saturation` has it)."""
    u = linear_n * saturation_per_n
    if abs(u) >= 1.0:
        return math.copysign(1.0 / (3.0 * saturation_per_n), u)
    return linear_n * (1.0 - abs(u) + u * u / 3.0)


class _Problem:
    """The stretches and the weighted residual of a candidate: the car's fitted parameters
    (their logarithms), 1 / mu, then each stretch's initial vy, r and its g_y."""

    def __init__(self, stretches: list[Stretch], belief: VehicleParams, fit_inertia: bool
                 ) -> None:
        self.stretches = stretches
        self.belief = belief
        self.names = ["cornering_stiffness_front_npr", "cornering_stiffness_rear_npr"]
        if fit_inertia:
            self.names.append("yaw_inertia_kgm2")
        self.n_global = len(self.names) + 1
        self.measured = [np.stack([s.yaw_rate_radps, s.lat_accel_mps2], axis=1)
                         for s in stretches]
        self.scale = np.array([max(float(np.sqrt(np.mean(np.concatenate(
            [y[:, j] for y in self.measured]) ** 2))), 1e-9) for j in range(2)])

    def vehicle(self, x: np.ndarray) -> VehicleParams:
        return replace(self.belief, **{n: float(math.exp(v)) for n, v in zip(
            self.names, x[:len(self.names)], strict=False)})

    def start(self) -> np.ndarray:
        """The belief, linear tyres, each stretch from rest at its measured yaw rate."""
        x = [math.log(getattr(self.belief, n)) for n in self.names] + [0.0]
        for y in self.measured:
            x += [0.0, float(y[0, 0]), 0.0]
        return np.array(x)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """1 / mu within [0, 1 / 0.1]; everything else free."""
        lower = np.full(self.n_global + _PER_STRETCH * len(self.stretches), -np.inf)
        upper = np.full(lower.size, np.inf)
        lower[self.n_global - 1], upper[self.n_global - 1] = 0.0, 10.0
        return lower, upper

    def sparsity(self) -> sp.csr_matrix:
        """Which residuals each parameter moves: the car's all, a stretch's own only its."""
        rows = [2 * y.shape[0] for y in self.measured]
        pattern = np.zeros((sum(rows), self.n_global + _PER_STRETCH * len(rows)), dtype=bool)
        pattern[:, :self.n_global] = True
        first = 0
        for i, n in enumerate(rows):
            col = self.n_global + _PER_STRETCH * i
            pattern[first:first + n, col:col + _PER_STRETCH] = True
            first += n
        return sp.csr_matrix(pattern)

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """Both outputs' residuals of every stretch (sample by sample), divided by
        :attr:`scale`."""
        car = self.vehicle(x)
        out = []
        for i, (stretch, y) in enumerate(zip(self.stretches, self.measured, strict=True)):
            col = self.n_global + _PER_STRETCH * i
            initial = (float(x[col]), float(x[col + 1]), float(x[col + 2]))
            yaw, lat = simulate(stretch, car, float(x[self.n_global - 1]), initial)
            out.append(((np.stack([yaw, lat], axis=1) - y) / self.scale).ravel())
        return np.concatenate(out)


def fit_vehicle(frames: list[DrivingFrames], belief: VehicleParams, *, fit_inertia: bool = True,
                min_speed_mps: float = 5.0, max_lat_accel_mps2: float = 3.0) -> VehicleFit:
    """The car of least output error over the stretches of ``frames`` (module docstring), the
    fields of ``belief`` held but the fitted ones."""
    check_limits(min_speed_mps, max_lat_accel_mps2)
    found = [s for f in frames for s in stretches(f, min_speed_mps, max_lat_accel_mps2)]
    if not found:
        raise RecordingError(
            f"no stretch of {MIN_STRETCH_S:.0f} s or more at {min_speed_mps:g} m/s or faster "
            f"with |LatAccel| <= {max_lat_accel_mps2:g} m/s^2 (VehicleDynamics and "
            "SteeringStatus frames without a gap)")
    problem = _Problem(found, belief, fit_inertia)
    options = {"jac_sparsity": problem.sparsity(), "bounds": problem.bounds(),
               "x_scale": "jac", "diff_step": 1e-5}
    result = least_squares(problem.residuals, problem.start(), **options)
    # weigh each output by its own residual (at least a thousandth of the signal: a fit to
    # noise-free data), then fit again from there
    res = result.fun.reshape(-1, 2)
    problem.scale = problem.scale * np.maximum(np.sqrt(np.mean(res**2, axis=0)), 1e-3)
    result = least_squares(problem.residuals, result.x, **options)
    samples = int(sum(s.t_s.size for s in found))
    dof = max(2 * samples - result.x.size, 1)
    s2 = float(result.fun @ result.fun) / dof
    jac = result.jac.toarray() if sp.issparse(result.jac) else np.asarray(result.jac)
    # least_squares zeroes the columns of the parameters at an active bound (1 / mu = 0: linear
    # tyres): those are held, not estimated
    free = np.flatnonzero(np.any(jac != 0.0, axis=0))
    k = len(problem.names)
    variance = np.full(jac.shape[1], math.inf)
    with contextlib.suppress(np.linalg.LinAlgError):  # singular: every error stays infinite
        variance[free] = np.diag(np.linalg.inv(jac[:, free].T @ jac[:, free])) * s2
    errors = dict(zip(problem.names, np.sqrt(np.maximum(variance[:k], 0.0)).tolist(),
                      strict=True))
    vehicle = problem.vehicle(result.x)
    unscaled = result.fun.reshape(-1, 2) * problem.scale
    rms = np.sqrt(np.mean(unscaled**2, axis=0))
    poor = [n for n, e in errors.items() if not e <= MAX_RELATIVE_ERROR]
    if poor:
        raise RecordingError(
            "the recordings do not determine " + ", ".join(
                f"{n} (standard error {errors[n]:.0%})" for n in poor)
            + ": drive lane changes or a sine steer, at two speeds or more, within "
            f"|LatAccel| <= {max_lat_accel_mps2:g} m/s^2" + (
                "; or hold the yaw inertia (--hold-inertia)"
                if "yaw_inertia_kgm2" in poor else ""))
    inverse_friction = float(result.x[problem.n_global - 1])
    return VehicleFit(vehicle, errors, float(rms[0]), float(rms[1]), samples, len(found),
                      1.0 / inverse_friction if inverse_friction > 1e-6 else math.inf)


def check_limits(min_speed_mps: float, max_lat_accel_mps2: float) -> None:
    """ValueError naming the flag unless 3 <= min speed <= 100 m/s (below 3 m/s the tyres'
    damping outruns RK4 at 10 ms frames) and 0 < max a_y <= 30 m/s^2."""
    if not (math.isfinite(min_speed_mps) and 3.0 <= min_speed_mps <= 100.0):
        raise ValueError(f"--min-speed {min_speed_mps}: want a speed in [3, 100] m/s")
    if not (math.isfinite(max_lat_accel_mps2) and 0.0 < max_lat_accel_mps2 <= 30.0):
        raise ValueError(f"--max-lat-accel {max_lat_accel_mps2}: want an acceleration in "
                         "(0, 30] m/s^2")


def vehicle_toml(fit: VehicleFit, command: str) -> str:
    """The fit as a controller parameter file (``[vehicle]``), with a comment header."""
    held = [n for n in ("mass_kg", "yaw_inertia_kgm2", "cg_to_front_m", "cg_to_rear_m")
            if n not in fit.relative_errors]
    friction = "none reached (linear)" if math.isinf(fit.friction) else f"{fit.friction:.2f}"
    lines = [
        "# Car identified from bus frames (VehicleDynamics, SteeringStatus): the single-track "
        "model with brush tyres",
        f"# command: {command}",
        f"# {fit.samples} samples in {fit.stretches} stretch(es); fit RMS yaw rate "
        f"{fit.rms_yaw_rate_radps:.3g} rad/s, lateral acceleration "
        f"{fit.rms_lat_accel_mps2:.3g} m/s^2",
        "# standard errors: " + ", ".join(f"{n} {e:.1%}" for n, e in fit.relative_errors.items()),
        f"# the tyres' friction the fit found (not part of the car): {friction}",
        "# held as given: " + ", ".join(held),
    ]
    v = fit.vehicle
    # the fitted values to 0.1 N/rad or kg m^2, far inside their errors; the held as given
    table = {n: round(getattr(v, n), 1) if n in fit.relative_errors else float(getattr(v, n))
             for n in ("mass_kg", "yaw_inertia_kgm2", "cg_to_front_m", "cg_to_rear_m",
                       "cornering_stiffness_front_npr", "cornering_stiffness_rear_npr")}
    return "\n".join(lines) + "\n" + tomli_w.dumps({"vehicle": table})


#: what ``python -m controller identify-vehicle --help`` says the command does
DESCRIPTION = (
    "Fit the car's cornering stiffness per tyre of each axle, and its yaw inertia, to bus "
    "frames: the yaw rate and lateral acceleration of VehicleDynamics against the linear "
    "single-track model driven by the measured road-wheel angle (SteeringStatus) at the "
    "measured speed, within the tyres' linear range. The mass and the axle distances are "
    "held (--config). Reads any log python-can reads and writes the [vehicle] table of a "
    "controller parameter file.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recordings", nargs="+", metavar="RECORDING",
                        help="logs python-can reads (.mcap of the harness, .asc, .blf, ...)")
    parser.add_argument("--out", required=True, metavar="FILE.toml",
                        help="write the [vehicle] table here")
    parser.add_argument("--config", metavar="FILE.toml", default=None,
                        help="controller parameter file whose [vehicle] mass and axle "
                             "distances are held (default: the tubesteer defaults)")
    parser.add_argument("--dbc", metavar="FILE.dbc", default=None,
                        help="the DBC to decode the frames with (default: the project's)")
    parser.add_argument("--hold-inertia", action="store_true",
                        help="hold the yaw inertia of --config instead of fitting it")
    parser.add_argument("--max-lat-accel", type=float, default=3.0, metavar="A",
                        help="largest |LatAccel| of a sample the fit takes [m/s^2] "
                             "(default 3.0: the tyres' linear range on a dry road)")
    parser.add_argument("--min-speed", type=float, default=5.0, metavar="V",
                        help="lowest speed of a sample the fit takes [m/s] (default 5.0)")


def command_line(args: argparse.Namespace) -> str:
    parts = ["python", "-m", "controller", "identify-vehicle", *args.recordings,
             "--out", args.out]
    for flag, value in (("--config", args.config), ("--dbc", args.dbc)):
        if value:
            parts += [flag, value]
    if args.hold_inertia:
        parts.append("--hold-inertia")
    if args.max_lat_accel != 3.0:
        parts += ["--max-lat-accel", str(args.max_lat_accel)]
    if args.min_speed != 5.0:
        parts += ["--min-speed", str(args.min_speed)]
    return shlex.join(parts)


def main(args: argparse.Namespace) -> int:
    try:
        check_limits(args.min_speed, args.max_lat_accel)
        params = load_params(args.config) if args.config else profile_defaults("tubesteer")
        db = load_database(args.dbc) if args.dbc else load_database()
        frames = [read_driving(p, db) for p in args.recordings]
        fit = fit_vehicle(frames, params.vehicle, fit_inertia=not args.hold_inertia,
                          min_speed_mps=args.min_speed, max_lat_accel_mps2=args.max_lat_accel)
    except (RecordingError, ParamsError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    Path(args.out).write_text(vehicle_toml(fit, command_line(args)), encoding="utf-8")
    v = fit.vehicle
    print(f"cornering stiffness per tyre {v.cornering_stiffness_front_npr:.0f} / "
          f"{v.cornering_stiffness_rear_npr:.0f} N/rad (front / rear), yaw inertia "
          f"{v.yaw_inertia_kgm2:.0f} kg m^2, over {fit.samples} samples in {fit.stretches} "
          f"stretch(es) -> {args.out}")
    return 0
