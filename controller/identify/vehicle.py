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
in which a real tyre leaves the brush model's curve), no gap of more than 2.5 frame periods;
VehicleDynamics at :data:`MIN_FRAME_RATE_HZ` or faster.

Fit: output error. Each stretch is simulated from its first sample (RK4 in steps short enough
for the car's damping, :func:`substeps_for`, the angle from its own frames at every node), its
initial vy and r and its g_y parameters of its own; the nonlinear least squares
(:func:`scipy.optimize.least_squares`, the Jacobian's sparsity given) runs over the logarithms of
the car's parameters (within 10 times the belief), 1 / mu (0: linear tyres) and those. Each
output's residual is divided by its RMS at a first fit, then fitted again (the two outputs
weighed by their own residual, not by their units). A parameter's standard error comes from the
Jacobian at the optimum (white residuals assumed: a lower bound where the model misses). Refused,
with what to check: a parameter known to worse than :data:`MAX_RELATIVE_ERROR` (what to drive), one
more than :data:`MAX_BELIEF_FACTOR` from the belief, a fit that explains less than
:data:`MIN_EXPLAINED` of an output's variance or does not settle in :data:`MAX_STEPS` (a sign
flipped, a steering-wheel angle for the road wheel's).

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

import numpy as np
import scipy.sparse as sp
import tomli_w
from scipy.optimize import least_squares
from scipy.signal import butter, sosfiltfilt

from controller.identify.recording import (
    DYNAMICS_MESSAGE,
    DrivingFrames,
    RecordingError,
    add_log_arguments,
    check_out,
    read_driving,
    write_out,
)
from controller.law.model import G_MPS2, VehicleParams
from controller.node.params import ParamsError, load_params, profile_defaults
from dbc.codec import load_database

#: the shortest stretch the fit takes [s]
MIN_STRETCH_S = 2.0
#: the cut-off of the zero-phase low-pass the measured angle is smoothed with [Hz]
STEER_FILTER_HZ = 5.0
#: a fitted parameter's largest relative standard error
MAX_RELATIVE_ERROR = 0.2
#: the largest RK4 step times the car's faster damping rate (:func:`substeps_for`)
MAX_RATE_STEP = 0.5
#: the slowest VehicleDynamics frames the fit takes [Hz]: the yaw dynamics are 1-3 Hz
MIN_FRAME_RATE_HZ = 20.0
#: how far from the belief a fitted parameter may land (a factor), and how much of each
#: output's variance the fit must explain: beyond either, the signals are not what the model
#: takes (a steering-wheel angle for the road wheel's, a sign flipped)
MAX_BELIEF_FACTOR = 4.0
MIN_EXPLAINED = 0.8
#: the most steps of each least-squares pass (a drive the model describes takes about ten)
MAX_STEPS = 40
#: the parameters of each stretch of its own: initial vy, initial r, g_y
_PER_STRETCH = 3


@dataclass(frozen=True)
class Stretch:
    """Samples of one stretch: the VehicleDynamics frames' times [s], speed [m/s], measured
    yaw rate [rad/s] and lateral specific force [m/s^2], and the road-wheel angle [rad] of the
    SteeringStatus frames that cover them, smoothed, at their own times ``steer_t_s`` [s]."""

    source: str
    t_s: np.ndarray
    speed_mps: np.ndarray
    yaw_rate_radps: np.ndarray
    lat_accel_mps2: np.ndarray
    steer_t_s: np.ndarray
    steer_rad: np.ndarray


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
    if not period <= 1.0 / MIN_FRAME_RATE_HZ + 1e-9:
        raise RecordingError(f"{frames.source}: {DYNAMICS_MESSAGE} every {period * 1e3:.0f} ms: "
                             f"the fit needs {MIN_FRAME_RATE_HZ:g} Hz or more (the car's yaw "
                             "dynamics are 1-3 Hz)")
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
            # the angle's frames from one before the stretch to one after it
            first = max(int(np.searchsorted(st, t[start], side="right")) - 1, 0)
            last = min(int(np.searchsorted(st, t[i - 1], side="left")) + 1, st.size)
            out.append(Stretch(frames.source, t[sel], frames.speed_mps[sel],
                               frames.yaw_rate_radps[sel], frames.lat_accel_mps2[sel],
                               st[first:last], _smooth(st[first:last],
                                                       frames.steering.status_rad[first:last],
                                                       s_period)))
        start = i if i < t.size and ok[i] else None
    return out


def _smooth(t_s: np.ndarray, angle_rad: np.ndarray, period_s: float) -> np.ndarray:
    """``angle_rad`` through the zero-phase low-pass of :data:`STEER_FILTER_HZ` (at most 0.4
    of its frames' rate), forwards and backwards; too few frames for its padding: as is."""
    sos = butter(4, min(STEER_FILTER_HZ, 0.4 / period_s), fs=1.0 / period_s, output="sos")
    if angle_rad.size <= 3 * (2 * len(sos) + 1):
        return angle_rad.copy()
    return sosfiltfilt(sos, angle_rad)


def simulate(stretch: Stretch, car: VehicleParams, inverse_friction: float,
             initial: tuple[float, float, float], substeps: int = 1
             ) -> tuple[np.ndarray, np.ndarray]:
    """The model's yaw rate [rad/s] and lateral specific force [m/s^2] on the stretch's
    samples, from ``initial`` = (vy [m/s], r [rad/s], g_y [m/s^2]), the tyres brush tyres of
    the car's stiffness whose friction is 1 / ``inverse_friction`` (0: linear tyres). RK4 in
    ``substeps`` equal steps over each frame spacing (:func:`substeps_for`), the angle linear
    between its own frames, the speed between the dynamics frames."""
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

    t = stretch.t_s
    n, half = t.size, 2 * substeps
    # RK4's nodes: each frame spacing cut into 2 x substeps halves; the angle at each from its
    # own frames, the speed linear between the dynamics frames
    nodes = np.append((t[:-1, None] + np.diff(t)[:, None] * (np.arange(half) / half)).ravel(),
                      t[-1])
    delta = np.interp(nodes, stretch.steer_t_s, stretch.steer_rad).tolist()
    speed = np.interp(nodes, t, stretch.speed_mps).tolist()
    yaw = np.empty(n)
    lat = np.empty(n)
    fyf, fyr = forces(vy, r, delta[0], speed[0])
    yaw[0], lat[0] = r, (fyf + fyr) / m
    for k in range(n - 1):
        h = (t[k + 1] - t[k]) / substeps
        for j in range(k * half, (k + 1) * half, 2):
            a1, b1 = rates(vy, r, delta[j], speed[j])
            a2, b2 = rates(vy + 0.5 * h * a1, r + 0.5 * h * b1, delta[j + 1], speed[j + 1])
            a3, b3 = rates(vy + 0.5 * h * a2, r + 0.5 * h * b2, delta[j + 1], speed[j + 1])
            a4, b4 = rates(vy + h * a3, r + h * b3, delta[j + 2], speed[j + 2])
            vy += h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            r += h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        j = (k + 1) * half
        fyf, fyr = forces(vy, r, delta[j], speed[j])
        yaw[k + 1], lat[k + 1] = r, (fyf + fyr) / m
    return yaw, lat


def substeps_for(stretch: Stretch, car: VehicleParams) -> int:
    """RK4 steps per frame spacing for :func:`simulate`: enough that the step times the
    faster of the car's two damping rates at its slowest speed, (2 Cf + 2 Cr) / (m vx) and
    (2 Cf lf^2 + 2 Cr lr^2) / (Iz vx), is at most :data:`MAX_RATE_STEP` (RK4 is stable to 2.8,
    and the fit may take the stiffnesses well above the belief it starts from)."""
    cf, cr = 2.0 * car.cornering_stiffness_front_npr, 2.0 * car.cornering_stiffness_rear_npr
    vx = float(np.min(stretch.speed_mps))
    rate = max((cf + cr) / (car.mass_kg * vx),
               (cf * car.cg_to_front_m**2 + cr * car.cg_to_rear_m**2)
               / (car.yaw_inertia_kgm2 * vx))
    return max(1, math.ceil(float(np.max(np.diff(stretch.t_s))) * rate / MAX_RATE_STEP))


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
        # fixed for the fit (a count that moved with the parameters would make the residual
        # jump between two finite-difference points)
        self.substeps = [substeps_for(s, belief) for s in stretches]
        self.scale = np.array([max(float(np.sqrt(np.mean(np.concatenate(
            [y[:, j] for y in self.measured]) ** 2))), 1e-9) for j in range(2)])

    def reweigh(self, residuals: np.ndarray) -> None:
        """Divide each output by its RMS residual at ``residuals`` (a first fit's) from now on,
        at least a thousandth of the signal (a fit to noise-free data)."""
        rms = np.sqrt(np.mean(residuals.reshape(-1, 2) ** 2, axis=0))
        self.scale = self.scale * np.maximum(rms, 1e-3)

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
        """The car's parameters within 10 times the belief either way (a fit that goes there
        is refused: :data:`MAX_BELIEF_FACTOR`), 1 / mu within [0, 1 / 0.1]; the stretches'
        own free."""
        lower = np.full(self.n_global + _PER_STRETCH * len(self.stretches), -np.inf)
        upper = np.full(lower.size, np.inf)
        k = len(self.names)
        start = self.start()[:k]
        lower[:k], upper[:k] = start - math.log(10.0), start + math.log(10.0)
        lower[k], upper[k] = 0.0, 10.0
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
            yaw, lat = simulate(stretch, car, float(x[self.n_global - 1]), initial,
                                self.substeps[i])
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
               "x_scale": "jac", "diff_step": 1e-5, "max_nfev": MAX_STEPS}
    result = least_squares(problem.residuals, problem.start(), **options)
    problem.reweigh(result.fun)
    result = least_squares(problem.residuals, result.x, **options)
    if result.status == 0:  # out of steps: frames the model does not describe
        raise RecordingError(
            f"the fit did not settle in {MAX_STEPS} steps: check the signals' scale and sign "
            "(SteerAngleMeas is the road wheel's angle, positive to the left, as are YawRate "
            "and LatAccel) and the --config's mass")
    samples = int(sum(s.t_s.size for s in found))
    dof = max(2 * samples - result.x.size, 1)
    s2 = float(result.fun @ result.fun) / dof
    jac = result.jac.toarray() if sp.issparse(result.jac) else np.asarray(result.jac)
    k = len(problem.names)
    variance = np.full(jac.shape[1], math.inf)
    with contextlib.suppress(np.linalg.LinAlgError):  # singular: every error stays infinite
        variance = np.diag(np.linalg.inv(jac.T @ jac)) * s2
    # a negative diagonal is an inverse lost to rounding: nothing is known of that parameter
    errors = dict(zip(problem.names, np.sqrt(np.where(variance[:k] >= 0.0, variance[:k],
                                                      math.inf)).tolist(), strict=True))
    vehicle = problem.vehicle(result.x)
    unscaled = result.fun.reshape(-1, 2) * problem.scale
    rms = np.sqrt(np.mean(unscaled**2, axis=0))
    _check_fit(problem, vehicle, errors, rms, max_lat_accel_mps2)
    inverse_friction = float(result.x[k])
    return VehicleFit(vehicle, errors, float(rms[0]), float(rms[1]), samples, len(found),
                      1.0 / inverse_friction if inverse_friction > 1e-6 else math.inf)


def _check_fit(problem: _Problem, vehicle: VehicleParams, errors: dict[str, float],
               rms: np.ndarray, max_lat_accel_mps2: float) -> None:
    """RecordingError unless every fitted parameter is known to :data:`MAX_RELATIVE_ERROR`,
    lands within :data:`MAX_BELIEF_FACTOR` of the belief, and the fit explains
    :data:`MIN_EXPLAINED` of each output's variance."""
    poor = [n for n, e in errors.items() if not e <= MAX_RELATIVE_ERROR]
    if poor:
        raise RecordingError(
            "the recordings do not determine " + ", ".join(
                f"{n} (standard error {errors[n]:.0%})" for n in poor)
            + ": drive lane changes or a sine steer, at two speeds or more, within "
            f"|LatAccel| <= {max_lat_accel_mps2:g} m/s^2" + (
                "; or hold the yaw inertia (--hold-inertia)"
                if "yaw_inertia_kgm2" in poor else ""))
    far = [f"{n} {getattr(vehicle, n):.4g} (belief {getattr(problem.belief, n):.4g})"
           for n in problem.names
           if not 1.0 / MAX_BELIEF_FACTOR <= getattr(vehicle, n) / getattr(problem.belief, n)
           <= MAX_BELIEF_FACTOR]
    measured = np.concatenate(problem.measured)
    spread = np.std(measured, axis=0)
    explained = 1.0 - (rms / np.maximum(spread, 1e-12)) ** 2
    unexplained = [f"{name} ({e:.0%} of its variance)" for name, e in
                   zip(("YawRate", "LatAccel"), explained, strict=True) if not e >= MIN_EXPLAINED]
    if far or unexplained:
        raise RecordingError(
            "the fit does not describe these frames: " + "; ".join(
                ([f"{', '.join(far)} more than {MAX_BELIEF_FACTOR:g} times off"] if far else [])
                + ([f"it explains only {', '.join(unexplained)}"] if unexplained else []))
            + ": check the signals' scale and sign (SteerAngleMeas is the road wheel's angle, "
            "positive to the left, as are YawRate and LatAccel) and the --config's mass")


def check_limits(min_speed_mps: float, max_lat_accel_mps2: float) -> None:
    """ValueError naming the flag unless 3 <= min speed <= 100 m/s (below it the linear
    single-track model means little) and 0 < max a_y <= 30 m/s^2."""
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
    "frames: the yaw rate and lateral acceleration of VehicleDynamics against the "
    "single-track model with brush tyres, driven by the measured road-wheel angle "
    "(SteeringStatus) at the measured speed, below --max-lat-accel. The mass and the axle "
    "distances are held (--config). Reads any log python-can reads, a drive steered by hand "
    "included, and writes the [vehicle] table of a controller parameter file. Drive lane "
    "changes or a sine steer, at two speeds or more; a drive that cannot tell the parameters "
    "apart is refused, saying what to drive.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_log_arguments(parser, "the [vehicle] table")
    parser.add_argument("--config", metavar="FILE.toml", default=None,
                        help="controller parameter file whose [vehicle] mass and axle "
                             "distances are held (default: the tubesteer defaults)")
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
        check_out(args.out)
        params = load_params(args.config) if args.config else profile_defaults("tubesteer")
        db = load_database(args.dbc) if args.dbc else load_database()
        frames = [read_driving(p, db) for p in args.recordings]
        fit = fit_vehicle(frames, params.vehicle, fit_inertia=not args.hold_inertia,
                          min_speed_mps=args.min_speed, max_lat_accel_mps2=args.max_lat_accel)
    except (RecordingError, ParamsError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not write_out(args.out, vehicle_toml(fit, command_line(args))):
        return 2
    v = fit.vehicle
    print(f"cornering stiffness per tyre {v.cornering_stiffness_front_npr:.0f} / "
          f"{v.cornering_stiffness_rear_npr:.0f} N/rad (front / rear), yaw inertia "
          f"{v.yaw_inertia_kgm2:.0f} kg m^2, over {fit.samples} samples in {fit.stretches} "
          f"stretch(es) -> {args.out}")
    return 0
