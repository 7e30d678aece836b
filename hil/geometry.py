"""Reference paths for the scenarios (pure numpy; no bus, no files).

Frame: x [m] along the initial direction of travel, y [m] to the left, as in
``controller.law.path``.

Paths given as a lateral offset y(x) (:class:`LateralProfile`): straight holds joined by smooth
transitions. A transition of length L from y0 to y1 starting at x0 is y0 + (y1 - y0) sigma(t),
t = (x - x0) / L, with

* ``quintic`` (default): sigma = 10 t^3 - 15 t^4 + 6 t^5, the minimum-jerk step; sigma' and sigma''
  vanish at both ends, so heading and curvature are continuous; max |sigma''| = 10 / sqrt(3).
* ``cosine``: sigma = (1 - cos(pi t)) / 2; the curvature jumps at the ends to its peak,
  max |sigma''| = pi^2 / 2.

The path's curvature is y'' / (1 + y'^2)^(3/2); its peak is at most max|sigma''| |y1 - y0| / L^2
and :attr:`LateralProfile.peak_curvature_1pm` evaluates it exactly (dense grid of the analytic
derivatives).

The double lane change of the paper's experiments (:func:`double_lane_change`; the paper does
not give its path): 50 m straight, a 3.5 m offset to the left over 50 m, 30 m held, back over
50 m, 70 m straight; 250 m in all. Peak curvature 8.04e-3 1/m (quintic), so the reference itself
demands v^2 kappa = 2.24 m/s^2 (0.23 g) at 60 km/h and 3.97 m/s^2 (0.40 g) at 80 km/h: the 0.4 g
of the paper's figures, within mu g on mu = 0.4 at 60 km/h and on mu = 0.6 at 80 km/h. Why these
lengths: the 50 m lead-in is 3 s at 60 km/h for the start transient to die out; the 30 m hold
(1.4-1.8 s) lets the first change settle before the second, as ISO 3888-1's 25 m section 3 does;
the 70 m lead-out holds the 24 m preview and the recovery.

The stress path of Falcone et al. 2007 (IEEE TCST 15(3), "Predictive active steering control for
autonomous vehicle systems"; :class:`FalconeTanhPath`): y = dy1/2 (1 + tanh z1) - dy2/2
(1 + tanh z2), z1 = 2.4/25 (x - 27.19) - 1.2, z2 = 2.4/21.95 (x - 56.46) - 1.2, dy1 = 4.05 m,
dy2 = 5.7 m. It ends 1.65 m right of its start; its peak curvature is 0.0271 1/m, a demand of
7.5 m/s^2 at 60 km/h (above mu g for any mu < 0.77): it tests failure, not tracking.

Cone courses (ISO 3888-1) and cone strikes are in :mod:`hil.cones`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.law.path import CURVATURE_HALF_WINDOW_M, ReferencePath

#: Samples per transition for the exact peak-curvature search: the peak is smooth, so the grid's
#: relative error is below (pi / 20000)^2 / 2, about 1e-8.
_PEAK_GRID = 20001

#: Default point spacing of generated paths [m]: a 20 ms cycle at 25 m/s moves 0.5 m.
PATH_SPACING_M = 0.5

_SHAPES = ("quintic", "cosine")


@dataclass(frozen=True)
class Transition:
    """A smooth change of lateral offset from ``y_from_m`` to ``y_to_m`` over
    [``x_start_m``, ``x_start_m + length_m``]."""

    x_start_m: float
    length_m: float
    y_from_m: float
    y_to_m: float

    @property
    def x_end_m(self) -> float:
        return self.x_start_m + self.length_m


@dataclass(frozen=True)
class LateralProfile:
    """y(x) over [x_start_m, x_end_m]: constant between transitions, which must not overlap.

    Attributes:
        x_start_m, x_end_m: extent of the path along x [m].
        y_start_m: lateral offset before the first transition [m].
        transitions: the transitions in increasing x; each starts at the level the previous one
            ended at.
        shape: ``quintic`` or ``cosine`` (module docstring).
    """

    x_start_m: float
    x_end_m: float
    y_start_m: float
    transitions: tuple[Transition, ...]
    shape: str = "quintic"

    def __post_init__(self) -> None:
        if self.shape not in _SHAPES:
            raise ValueError(f"LateralProfile.shape must be one of {_SHAPES}, got {self.shape!r}")
        values = [self.x_start_m, self.x_end_m, self.y_start_m] + [
            v for tr in self.transitions
            for v in (tr.x_start_m, tr.length_m, tr.y_from_m, tr.y_to_m)]
        if not all(math.isfinite(v) for v in values):
            raise ValueError("LateralProfile: every length and offset must be finite")
        if self.x_end_m <= self.x_start_m:
            raise ValueError(f"LateralProfile: x_end_m ({self.x_end_m}) must exceed x_start_m "
                             f"({self.x_start_m})")
        level, x_prev = self.y_start_m, self.x_start_m
        for i, tr in enumerate(self.transitions):
            if tr.length_m <= 0.0:
                raise ValueError(f"LateralProfile.transitions[{i}].length_m must be positive, "
                                 f"got {tr.length_m}")
            if tr.x_start_m < x_prev or tr.x_end_m > self.x_end_m:
                raise ValueError(f"LateralProfile.transitions[{i}] overlaps its neighbour or "
                                 f"leaves [x_start_m, x_end_m]")
            if tr.y_from_m != level:
                raise ValueError(f"LateralProfile.transitions[{i}].y_from_m is {tr.y_from_m}, "
                                 f"but the offset there is {level}")
            level, x_prev = tr.y_to_m, tr.x_end_m

    @property
    def length_x_m(self) -> float:
        """Extent along x [m] (the arc length is slightly longer)."""
        return self.x_end_m - self.x_start_m

    def offset(self, x_m: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(y, dy/dx, d2y/dx2) at ``x_m`` [m, -, 1/m], exact."""
        x = np.asarray(x_m, dtype=float)
        y = np.full_like(x, self.y_start_m)
        dy = np.zeros_like(x)
        ddy = np.zeros_like(x)
        for tr in self.transitions:
            t = np.clip((x - tr.x_start_m) / tr.length_m, 0.0, 1.0)
            inside = (x > tr.x_start_m) & (x < tr.x_end_m)
            h = tr.y_to_m - tr.y_from_m
            s0, s1, s2 = _sigma(t, self.shape)
            y = y + h * s0
            dy = dy + np.where(inside, h * s1 / tr.length_m, 0.0)
            ddy = ddy + np.where(inside, h * s2 / tr.length_m**2, 0.0)
        return y, dy, ddy

    def curvature_1pm(self, x_m: np.ndarray | float) -> np.ndarray:
        """Exact curvature of the curve y(x) [1/m], left turn positive."""
        _, dy, ddy = self.offset(x_m)
        return ddy / (1.0 + dy * dy) ** 1.5

    @property
    def peak_curvature_1pm(self) -> float:
        """max |curvature| over the path [1/m]."""
        peak = 0.0
        for tr in self.transitions:
            x = np.linspace(tr.x_start_m, tr.x_end_m, _PEAK_GRID)[1:-1]
            peak = max(peak, float(np.max(np.abs(self.curvature_1pm(x)))))
        return peak

    def path(self, spacing_m: float = PATH_SPACING_M, speed_mps: float | None = None,
             curvature_half_window_m: float = CURVATURE_HALF_WINDOW_M) -> ReferencePath:
        """The profile sampled every ``spacing_m`` along x, optionally at a constant speed."""
        x = _grid(self.x_start_m, self.x_end_m, spacing_m)
        y, _, _ = self.offset(x)
        return ReferencePath.from_points(x, y, _speeds(speed_mps, x.size),
                                         curvature_half_window_m=curvature_half_window_m)


def double_lane_change(offset_m: float = 3.5, transition_m: float = 50.0, hold_m: float = 30.0,
                       lead_in_m: float = 50.0, lead_out_m: float = 70.0,
                       shape: str = "quintic") -> LateralProfile:
    """The smooth double lane change of the module docstring (to the left for offset_m > 0)."""
    require_positive(transition_m=transition_m, hold_m=hold_m)
    require_non_negative(lead_in_m=lead_in_m, lead_out_m=lead_out_m)
    first = Transition(lead_in_m, transition_m, 0.0, offset_m)
    back = Transition(first.x_end_m + hold_m, transition_m, offset_m, 0.0)
    return LateralProfile(0.0, back.x_end_m + lead_out_m, 0.0, (first, back), shape)


def lateral_step(offset_m: float, transition_m: float = 5.0, lead_in_m: float = 50.0,
                 lead_out_m: float = 150.0, shape: str = "quintic") -> LateralProfile:
    """A straight that steps sideways by ``offset_m`` over a short ``transition_m``.

    The default 5 m is under a third of a second at 60 km/h, so the car sees a step of the
    reference and its response shows how e_y settles; the path itself stays smooth (the
    steepest heading is atan(1.875 offset / transition)). 150 m of lead-out leave ~9 s at
    60 km/h to settle.
    """
    require_positive(transition_m=transition_m)
    require_non_negative(lead_in_m=lead_in_m, lead_out_m=lead_out_m)
    step = Transition(lead_in_m, transition_m, 0.0, offset_m)
    return LateralProfile(0.0, step.x_end_m + lead_out_m, 0.0, (step,), shape)


def circle(radius_m: float, length_m: float, spacing_m: float = PATH_SPACING_M,
           left: bool = True, speed_mps: float | None = None,
           curvature_half_window_m: float = CURVATURE_HALF_WINDOW_M) -> ReferencePath:
    """A constant-radius arc of arc length ``length_m`` (more than one lap is allowed),
    starting at the origin heading +x, turning left (centre at (0, R)) or right."""
    require_positive(radius_m=radius_m, length_m=length_m)
    s = _grid(0.0, length_m, spacing_m)
    phi = s / radius_m
    sign = 1.0 if left else -1.0
    x = radius_m * np.sin(phi)
    y = sign * radius_m * (1.0 - np.cos(phi))
    return ReferencePath.from_points(x, y, _speeds(speed_mps, s.size),
                                     curvature_half_window_m=curvature_half_window_m)


@dataclass(frozen=True)
class FalconeTanhPath:
    """The double lane change of Falcone et al. 2007 (module docstring), a stress scenario."""

    x_start_m: float = 0.0
    #: 150 m: beyond x = 140 m both tanh terms are within 1e-6 of their final values.
    x_end_m: float = 150.0
    dx1_m: float = 25.0
    dx2_m: float = 21.95
    dy1_m: float = 4.05
    dy2_m: float = 5.7
    x1_m: float = 27.19
    x2_m: float = 56.46

    def __post_init__(self) -> None:
        if not self.x_end_m > self.x_start_m:
            raise ValueError("FalconeTanhPath: x_end_m must exceed x_start_m")

    def offset(self, x_m: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(y, dy/dx, d2y/dx2) at ``x_m`` [m, -, 1/m], exact."""
        x = np.asarray(x_m, dtype=float)
        y = np.zeros_like(x)
        dy = np.zeros_like(x)
        ddy = np.zeros_like(x)
        for sign, dxi, dyi, xi in ((1.0, self.dx1_m, self.dy1_m, self.x1_m),
                                   (-1.0, self.dx2_m, self.dy2_m, self.x2_m)):
            a = 2.4 / dxi
            th = np.tanh(a * (x - xi) - 1.2)
            sech2 = 1.0 - th * th
            y = y + sign * dyi / 2.0 * (1.0 + th)
            dy = dy + sign * dyi / 2.0 * a * sech2
            ddy = ddy - sign * dyi * a * a * sech2 * th
        return y, dy, ddy

    def curvature_1pm(self, x_m: np.ndarray | float) -> np.ndarray:
        _, dy, ddy = self.offset(x_m)
        return ddy / (1.0 + dy * dy) ** 1.5

    @property
    def peak_curvature_1pm(self) -> float:
        x = np.linspace(self.x_start_m, self.x_end_m, 10 * _PEAK_GRID)
        return float(np.max(np.abs(self.curvature_1pm(x))))

    def path(self, spacing_m: float = PATH_SPACING_M, speed_mps: float | None = None,
             curvature_half_window_m: float = CURVATURE_HALF_WINDOW_M) -> ReferencePath:
        x = _grid(self.x_start_m, self.x_end_m, spacing_m)
        y, _, _ = self.offset(x)
        return ReferencePath.from_points(x, y, _speeds(speed_mps, x.size),
                                         curvature_half_window_m=curvature_half_window_m)


def peak_lateral_acceleration_mps2(path: ReferencePath, speed_mps: float | None = None) -> float:
    """The lateral acceleration the reference itself demands: max v^2 |kappa| [m/s^2].

    At the constant ``speed_mps`` if given, else along the path's own speed profile.
    """
    if speed_mps is None:
        if path.speed_mps is None:
            raise ValueError("peak_lateral_acceleration_mps2: the path has no speed; give "
                             "speed_mps")
        return float(np.max(path.speed_mps**2 * np.abs(path.curvature_1pm)))
    require_non_negative(speed_mps=speed_mps)
    return float(speed_mps**2 * np.max(np.abs(path.curvature_1pm)))


def time_above_lateral_acceleration_s(path: ReferencePath, speed_mps: float, limit_mps2: float,
                                      step_m: float = 0.05) -> float:
    """How long the reference itself demands more than ``limit_mps2`` (v^2 |kappa| > limit) when
    driven at the constant ``speed_mps`` from its start to its end [s]."""
    require_non_negative(speed_mps=speed_mps)
    if speed_mps == 0.0 or path.length_m <= 0.0:
        return 0.0
    s = np.arange(0.5 * step_m, path.length_m, step_m)
    kappa = np.interp(s, path.s_m, path.curvature_1pm)
    return float(np.count_nonzero(speed_mps**2 * np.abs(kappa) > limit_mps2) * step_m / speed_mps)


def _sigma(t: np.ndarray, shape: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The unit step sigma(t) and its first two derivatives in t."""
    if shape == "quintic":
        return (t**3 * (10.0 - 15.0 * t + 6.0 * t * t), 30.0 * t * t * (1.0 - t) ** 2,
                60.0 * t * (1.0 - t) * (1.0 - 2.0 * t))
    return (0.5 * (1.0 - np.cos(np.pi * t)), 0.5 * np.pi * np.sin(np.pi * t),
            0.5 * np.pi**2 * np.cos(np.pi * t))


def _grid(start: float, end: float, spacing_m: float) -> np.ndarray:
    """Evenly spaced samples from start to end inclusive, no farther apart than spacing_m."""
    require_positive(spacing_m=spacing_m)
    count = max(3, math.ceil((end - start) / spacing_m - 1e-9) + 1)
    return np.linspace(start, end, count)


def _speeds(speed_mps: float | None, n: int) -> np.ndarray | None:
    if speed_mps is None:
        return None
    require_non_negative(speed_mps=speed_mps)
    return np.full(n, float(speed_mps))


def require_positive(**values: float) -> None:
    for name, v in values.items():
        if not (isinstance(v, int | float) and math.isfinite(v) and v > 0.0):
            raise ValueError(f"{name} must be finite and positive, got {v!r}")


def require_non_negative(**values: float) -> None:
    for name, v in values.items():
        if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
            raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
