"""How far a path's points scatter about a smooth line, and what the path makes of it: the
half-width of the curvature fit that averages the scatter out, points thinned where they crowd
it, and the noise it adds to an error measured against the path.

A path recorded by driving it (a GNSS track) or digitised from a map has points that scatter by
centimetres about the road. :class:`controller.law.path.ReferencePath` takes the curvature as
the slope of a line fitted to the segment headings over +-w. Each segment's heading carries the
difference of its two points' errors over its length, so the fit's slope carries about the
difference of the errors at the window's two ends over its length squared: for points
scattering by eps across the path,

    sigma_kappa = (3 / sqrt(2)) eps / w^2,

whatever the spacing. At the fixed w = 2 m, 1 cm of scatter gives 5e-3 1/m: at 25 m/s,
3 m/s^2 of lateral acceleration that the road does not ask, which the MPC chases at the EPS's
rate limit. The fit's bias grows as w^2 (about kappa'' w^2 / 10), so the half-width is the least
that keeps sigma_kappa within :data:`MAX_CURVATURE_NOISE_1PM`, and never below the fixed
:data:`CURVATURE_HALF_WINDOW_M`: a scatter below
:data:`ROUNDING_SCATTER_M` (points computed from a curve, rounded) keeps that one, the path's
points as they are and no noise added to the pose's.

The scatter: the height h_i of point i above the chord of its neighbours is about kappa a b / 2
on a smooth curve (a, b the two segments' lengths), plus the points' errors across the path.
The second difference h_(i-1) - 2 h_i + h_(i+1) cancels a curvature that changes linearly
(leaving about kappa'' ds^4 / 2) and keeps the errors, with variance 17.5 eps^2 for equal
spacing and independent errors of std eps. eps is read from its median absolute value (so that
the few places where the curve itself bends at once, a clothoid's end or a polyline's corner,
do not count), from :data:`MIN_READINGS` of them at least.

Crowded points: where points lie closer together than :data:`MIN_SPACING_PER_SCATTER` scatters
(a track recorded at 50 Hz while creeping, or standing), a segment's heading and its length are
mostly the points' errors: the fit's average no longer cancels them, and the arc length grows
with every jitter (2.6 times the road's for 2 cm at 1 cm spacing). Such points are dropped
until the next is that far from the last kept one (:func:`thinned`).
"""

from __future__ import annotations

import math

import numpy as np

#: Default half-width of the curvature fit [m] (:mod:`controller.law.path`). The fit's bias is
#: about kappa'' w^2 / 10, which keeps the peak curvature of a 3.5 m lane change over 50 m
#: within 1 %. Noisy points need more: 1 cm of noise gives about 5e-3 1/m of curvature noise
#: here, 2e-4 at 10 m, and a path whose points scatter gets it (:func:`fit_half_window_m`).
CURVATURE_HALF_WINDOW_M = 2.0

#: The curvature noise [1/m] the fit's half-width is chosen for: 0.3 m/s^2 of lateral
#: acceleration at 25 m/s, spread over the window's length (10-25 m), not from one cycle to the
#: next. Chosen on GNSS-like tracks (docs/method.md, "A path recorded by driving it").
MAX_CURVATURE_NOISE_1PM = 5e-4

#: The most the half-width is widened to [m]: reached at a scatter of about 15 cm, which is
#: not a road's centre line; a wider fit would round the curves themselves off.
MAX_HALF_WINDOW_M = 25.0

#: The least spacing of a scattered path's points, in scatters [-] (:func:`thinned`): a
#: segment's heading error is then within 0.05 rad, and its length's within 5 %.
MIN_SPACING_PER_SCATTER = 30.0

#: The fewest second differences the scatter is read from [-]: fewer read as no scatter.
MIN_READINGS = 8

# the fit's slope error per unit of scatter, times w^2 (module docstring)
_SLOPE_NOISE_PER_SCATTER = 3.0 / math.sqrt(2.0)
# |N(0, 17.5)|'s median over its std: the second difference's spread per unit of scatter
_MEDIAN_ABS_SECOND_DIFFERENCE = 0.6744897501960817 * math.sqrt(17.5)


def fit_half_window_m(scatter_m: float, minimum_m: float) -> float:
    """w [m]: the least half-width of the heading fit that keeps the curvature noise of points
    scattering by ``scatter_m`` [m] within :data:`MAX_CURVATURE_NOISE_1PM`, at least
    ``minimum_m`` and at most :data:`MAX_HALF_WINDOW_M`."""
    wanted = math.sqrt(_SLOPE_NOISE_PER_SCATTER * scatter_m / MAX_CURVATURE_NOISE_1PM)
    return min(max(wanted, minimum_m), max(MAX_HALF_WINDOW_M, minimum_m))


#: The scatter [m] below which the default half-width already holds the curvature noise
#: (0.94 mm): rounding, or a curve's own points.
ROUNDING_SCATTER_M = (MAX_CURVATURE_NOISE_1PM * CURVATURE_HALF_WINDOW_M**2
                      / _SLOPE_NOISE_PER_SCATTER)


def point_scatter_m(x_m: np.ndarray, y_m: np.ndarray) -> float:
    """eps [m]: the scatter of the points across the path (module docstring); 0 where fewer
    than :data:`MIN_READINGS` second differences can be taken. The points must be finite and
    distinct, as :func:`controller.law.path.build_path` checks."""
    x = np.asarray(x_m, dtype=float)
    y = np.asarray(y_m, dtype=float)
    if x.size < 3:
        return 0.0
    cx, cy = x[2:] - x[:-2], y[2:] - y[:-2]  # the neighbours' chords
    chord = np.hypot(cx, cy)
    # a point that lies on its neighbour (a path that turns back) has no chord: no height
    ok = chord > 0.0
    height = (cx * (y[1:-1] - y[:-2]) - cy * (x[1:-1] - x[:-2]))[ok] / chord[ok]
    second = height[:-2] - 2.0 * height[1:-1] + height[2:]
    if second.size < MIN_READINGS:
        return 0.0
    return float(np.median(np.abs(second)) / _MEDIAN_ABS_SECOND_DIFFERENCE)


def thinned(x_m: np.ndarray, y_m: np.ndarray, scatter_m: float) -> np.ndarray:
    """The indices of the points kept of a path scattering by ``scatter_m`` [m]: the first,
    then each at least :data:`MIN_SPACING_PER_SCATTER` scatters from the last kept, and the
    last point in place of the last kept if that one lies closer to it. All of them for a
    scatter below :data:`ROUNDING_SCATTER_M`, or points that lie that far apart already."""
    x = np.asarray(x_m, dtype=float)
    y = np.asarray(y_m, dtype=float)
    spacing = MIN_SPACING_PER_SCATTER * scatter_m
    if scatter_m < ROUNDING_SCATTER_M or bool(np.all(np.hypot(np.diff(x), np.diff(y))
                                                     >= spacing)):
        return np.arange(x.size)
    keep = [0]
    last_x, last_y = float(x[0]), float(y[0])
    for i in range(1, x.size):  # only for a scattered path with crowded points
        xi, yi = float(x[i]), float(y[i])
        if math.hypot(xi - last_x, yi - last_y) >= spacing:
            keep.append(i)
            last_x, last_y = xi, yi
    if keep[-1] != x.size - 1:
        if len(keep) > 1:
            keep[-1] = x.size - 1
        else:
            keep.append(x.size - 1)
    return np.asarray(keep)


def reference_noise(scatter_m: float, half_window_m: float,
                    spacing_m: float) -> tuple[float, float]:
    """The noise [m, rad] the path's own points add to a lateral and a heading error measured
    against it: their scatter, and the fitted heading's (the mean of the segment headings over
    the fit's half-span, at least a segment, telescopes to the difference of its two ends'
    errors over its length). None below :data:`ROUNDING_SCATTER_M`. The scatter is fixed in
    space, not white in time: this is the variance it adds, taken as independent of the
    pose's."""
    if not scatter_m >= ROUNDING_SCATTER_M:
        return 0.0, 0.0
    span = max(half_window_m, spacing_m)
    return scatter_m, scatter_m / (math.sqrt(2.0) * span)
