"""How far a path's points scatter about a smooth line, and the half-width of the curvature fit
that averages the scatter out.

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
:data:`controller.law.path.CURVATURE_HALF_WINDOW_M`: points computed from a curve (a scatter of
rounding) keep that one.

The scatter: the height h_i of point i above the chord of its neighbours is about kappa a b / 2
on a smooth curve (a, b the two segments' lengths), which changes slowly along it, plus the
points' errors across the path. The difference of two successive heights cancels the curve and
keeps the errors, with variance 5 eps^2 for equal spacing and independent errors of std eps.
eps is read from the median of |h_(i+1) - h_i| (so that the few places where the curve itself
bends at once, a clothoid's end or a polyline's corner, do not count).
"""

from __future__ import annotations

import math

import numpy as np

#: The curvature noise [1/m] the fit's half-width is chosen for: 0.3 m/s^2 of lateral
#: acceleration at 25 m/s, spread over the window's length (10-25 m), not from one cycle to the
#: next. Chosen on GNSS-like tracks (docs/method.md, "A path recorded by driving it").
MAX_CURVATURE_NOISE_1PM = 5e-4

#: The most the half-width is widened to [m]: a scatter that asks for more (above about 10 cm)
#: is not a road's centre line, and a wider fit would round off the curves themselves.
MAX_HALF_WINDOW_M = 25.0

#: The shortest chord a heading of the fit is taken over, in scatters [-] (:func:`chord_segments`):
#: its heading's error is then within 0.05 rad, and its length's within 5 %.
CHORD_PER_SCATTER = 30.0

# the fit's slope error per unit of scatter, times w^2 (module docstring)
_SLOPE_NOISE_PER_SCATTER = 3.0 / math.sqrt(2.0)
# |N(0, 5)|'s median over its std: the height difference's spread per unit of scatter
_MEDIAN_ABS_HEIGHT_STEP = 0.6744897501960817 * math.sqrt(5.0)


def point_scatter_m(x_m: np.ndarray, y_m: np.ndarray) -> float:
    """eps [m]: the scatter of the points across the path (module docstring); 0 for fewer
    than 4 points. The points must be distinct, as :func:`controller.law.path.build_path`
    checks."""
    x = np.asarray(x_m, dtype=float)
    y = np.asarray(y_m, dtype=float)
    if x.size < 4:
        return 0.0
    cx, cy = x[2:] - x[:-2], y[2:] - y[:-2]  # the neighbours' chords
    chord = np.hypot(cx, cy)
    # a point that lies on its neighbour (a path that turns back) has no chord: no height
    ok = chord > 0.0
    height = (cx * (y[1:-1] - y[:-2]) - cy * (x[1:-1] - x[:-2]))[ok] / chord[ok]
    if height.size < 2:
        return 0.0
    return float(np.median(np.abs(np.diff(height))) / _MEDIAN_ABS_HEIGHT_STEP)


def fit_half_window_m(scatter_m: float, minimum_m: float) -> float:
    """w [m]: the least half-width of the heading fit that keeps the curvature noise of points
    scattering by ``scatter_m`` [m] within :data:`MAX_CURVATURE_NOISE_1PM`, at least
    ``minimum_m`` and at most :data:`MAX_HALF_WINDOW_M`."""
    wanted = math.sqrt(_SLOPE_NOISE_PER_SCATTER * scatter_m / MAX_CURVATURE_NOISE_1PM)
    return min(max(wanted, minimum_m), max(MAX_HALF_WINDOW_M, minimum_m))


def heading_noise_rad(scatter_m: float, half_window_m: float) -> float:
    """The noise [rad] of the fitted heading of points scattering by ``scatter_m`` [m] across
    the path, fitted over +-``half_window_m`` [m]: the mean of the segment headings over the
    window telescopes to the difference of its two end points' errors over 2 w."""
    if half_window_m <= 0.0:
        return math.inf if scatter_m > 0.0 else 0.0
    return scatter_m / (math.sqrt(2.0) * half_window_m)


def chord_segments(scatter_m: float, spacing_m: float) -> int:
    """How many of the polyline's segments each heading of the fit spans [-]: one, unless the
    points lie so close that their scatter is a sizeable part of a segment (a track recorded at
    50 Hz while driving slowly). A segment's heading is then mostly the points' error and its
    length too, which the fit's average over the window no longer cancels; a chord at least
    :data:`CHORD_PER_SCATTER` scatters long keeps both errors within a few per cent."""
    if not spacing_m > 0.0:
        return 1
    return max(1, math.ceil(CHORD_PER_SCATTER * scatter_m / spacing_m))
