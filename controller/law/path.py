"""The reference path: a polyline in the local pose frame, with arc length, heading, curvature.

Frame. x [m] east-like, y [m] north-like, heading psi [rad] counter-clockwise from +x; curvature
is positive for a left turn, and a point left of the path has a positive lateral error. This is
the frame of the pose the controller receives, and of the error state of ``controller.law.model``.

Heading and curvature (the method). Each segment j between points j and j+1 has the exact chord
heading theta_j = atan2(dy, dx), which on a circle equals the tangent heading at the segment's
arc midpoint. The headings are unwrapped (continuous in s) and, at every point i, a straight line
theta(s) = a + b (s - s_i) is fitted by least squares to the segment headings whose midpoints lie
within ``curvature_half_window_m`` of s_i (never fewer than the two segments adjacent to i). The
point's curvature is the slope b and its heading the fit's value a. Why this method: it is exact on
a circle and on a clothoid (heading quadratic in s, so the symmetric fit's slope is exact), it
reduces to the usual three-point discrete curvature when the window holds only the two adjacent
segments, and widening the window averages out position noise (a point error epsilon spread over
a window of width w costs about epsilon / w^2 of curvature instead of epsilon / ds^2). The
half-width is ``CURVATURE_HALF_WINDOW_M`` unless the points scatter about a smooth line by more
than rounding does (a recorded track): then it is widened to average the scatter out, and points
that crowd their scatter are dropped (:mod:`controller.law.path_scatter`). Between points,
heading and curvature are interpolated linearly in s; positions lie on the polyline.

Projection. :meth:`ReferencePath.project` finds the nearest point of the polyline to (x, y) among
the segments within ``window_m`` of a hint (the index returned by the previous cycle), so a cycle
costs a fixed small amount of work however long the path. Only when there is no hint, or the
nearest point of the window lies on the window's boundary (the car has left the window), is the
whole path scanned. On a path that passes the same place twice (laps of a circle, a crossing) the
hint is what keeps the projection on the right pass; a full scan takes the nearest pass, and of
passes within ``TIE_TOLERANCE_M`` of equally near (coinciding laps) the one with the smallest s.

The path file (CSV) is read and written by :mod:`controller.law.path_file`; the checks of its
points, which every path passes, are :func:`build_path`'s.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

# the default half-width of the curvature fit lives with the rule that widens it
from controller.law.path_scatter import (
    CURVATURE_HALF_WINDOW_M,
    fit_half_window_m,
    point_scatter_m,
    thinned,
)

#: Consecutive points closer than this [m] are refused as duplicates (a zero-length segment has
#: no heading). 1 micrometre is far below any survey resolution and far above float noise.
DUPLICATE_TOLERANCE_M = 1e-6

#: The largest |x| and |y| of a point [m]: 1000 km, far beyond any local metric frame (the bus's
#: PoseX and PoseY reach 80 km). Past it the arc length's sums and the curvature fit's moments
#: lose the path to float rounding, and near the float maximum overflow: a point at 1e308 m made
#: a path of infinite length with headings that are not numbers.
MAX_COORDINATE_M = 1e6

#: Default minimum path length [m]: a shorter path is a truncated file or a unit mistake (mm for
#: m); it is less than the 0.5 s a car covers at the lowest scheduled speed (3 m/s) times ten.
MIN_PATH_LENGTH_M = 10.0

#: Default half-width of the projection window [m]: at 40 m/s a 20 ms cycle moves 0.8 m, so the
#: nearest point of the next cycle lies well inside; preview points a few metres off the hint too.
PROJECTION_WINDOW_M = 25.0

#: Two passes of the path nearer than this [m] to each other count as one place for the
#: projection, so that the earlier pass wins. Laps of a circle sampled at different phases differ
#: by up to the chord's sagitta ds^2 / (8 R): 0.6 mm at 0.5 m spacing on R = 50 m.
TIE_TOLERANCE_M = 1e-3

#: The most segments :meth:`ReferencePath.foot_near` descends before it searches the whole
#: window instead: a preview point lies a few segments from its hint; 16 covers 8 m at 0.5 m.
MAX_DESCENT_SEGMENTS = 16

#: Window widths whose per-hint bounds a path keeps (a node uses one or two).
_WINDOW_CACHE_ENTRIES = 4



def wrap_angle_rad(angle_rad: float) -> float:
    """``angle_rad`` wrapped to [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class Projection:
    """The nearest point of the path to a query point.

    Attributes:
        index: the segment [index, index + 1] holding the foot point; pass it back as the hint.
        s_m: arc length of the foot point along the path [m].
        x_m, y_m: the foot point [m].
        heading_rad: path heading at the foot point [rad], in [-pi, pi).
        curvature_1pm: path curvature at the foot point [1/m], left turn positive.
        lateral_error_m: signed distance of the query point from the path [m], left positive.
        speed_mps: the path's reference speed at the foot point [m/s], None if it has none.
        off_end: the query point lies before the start or beyond the end of the path (the foot
            is clamped to an end point, and the lateral error is then the distance to it).
        full_scan: the whole path was searched (no hint, or the window did not hold the minimum).
    """

    index: int
    s_m: float
    x_m: float
    y_m: float
    heading_rad: float
    curvature_1pm: float
    lateral_error_m: float
    speed_mps: float | None
    off_end: bool
    full_scan: bool

    def heading_error_rad(self, psi_rad: float) -> float:
        """e_psi = psi - psi_path, wrapped to [-pi, pi) [rad]."""
        return wrap_angle_rad(psi_rad - self.heading_rad)


@dataclass(frozen=True)
class PathSample:
    """The path at one arc length (see :meth:`ReferencePath.sample`)."""

    index: int
    s_m: float
    x_m: float
    y_m: float
    heading_rad: float
    curvature_1pm: float
    speed_mps: float | None


@dataclass(frozen=True, eq=False)
class ReferencePath:
    """A validated reference path; build it with :meth:`from_points` or :func:`load_csv`.

    All arrays are read-only, of length n >= 3, indexed by point.

    Attributes:
        x_m, y_m: the points [m] (of a scattered path, those that do not crowd their scatter:
            :func:`controller.law.path_scatter.thinned`).
        s_m: arc length along the polyline from the first point [m], strictly increasing.
        heading_rad: heading at each point [rad], unwrapped (continuous along the path).
        curvature_1pm: curvature at each point [1/m], left turn positive.
        speed_mps: reference speed at each point [m/s], or None.
        curvature_half_window_m: the half-width of the heading fit that produced them [m].
        point_scatter_m: how far the points scatter about a smooth line, across it [m]
            (:func:`controller.law.path_scatter.point_scatter_m`): a lateral error measured
            against the polyline carries about this much of the points' own error.
    """

    x_m: np.ndarray
    y_m: np.ndarray
    s_m: np.ndarray
    heading_rad: np.ndarray
    curvature_1pm: np.ndarray
    speed_mps: np.ndarray | None
    curvature_half_window_m: float
    point_scatter_m: float
    _seg_len_m: np.ndarray = field(repr=False)
    _seg_dx: np.ndarray = field(init=False, repr=False, compare=False)
    _seg_dy: np.ndarray = field(init=False, repr=False, compare=False)
    _inv_len_sq: np.ndarray = field(init=False, repr=False, compare=False)
    _rows: tuple[memoryview, ...] = field(init=False, repr=False, compare=False)
    _windows: dict[float, tuple[list[int], list[int]]] = field(init=False, repr=False,
                                                              compare=False)

    def __post_init__(self) -> None:
        # Direct construction is for from_points; this only guards against mismatched arrays.
        n = self.x_m.shape[0] if self.x_m.ndim == 1 else -1
        arrays = [self.y_m, self.s_m, self.heading_rad, self.curvature_1pm] + (
            [] if self.speed_mps is None else [self.speed_mps])
        if n < 3 or any(a.shape != (n,) for a in arrays) or self._seg_len_m.shape != (n - 1,):
            raise ValueError("ReferencePath: arrays of mismatched shape; build it with "
                             "ReferencePath.from_points")
        # Per-segment terms of the projection, formed once: a cycle then pays only for the
        # few vector operations of the search itself.
        seg_dx, seg_dy = np.diff(self.x_m), np.diff(self.y_m)
        inv_len_sq = 1.0 / self._seg_len_m**2
        for name, value in (("_seg_dx", seg_dx), ("_seg_dy", seg_dy),
                            ("_inv_len_sq", inv_len_sq)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        # x, y, dx, dy, 1 / len^2 for foot_near's and foot's per-segment arithmetic, which runs
        # on the latency path: indexing a memoryview gives a Python float in half the time of
        # ndarray.item and copies nothing. Lists (tolist) would save a further ~15 % of
        # foot_near's instructions but hold 16 MB of float objects for a 100,000-point path.
        object.__setattr__(self, "_rows", tuple(
            memoryview(a) for a in (self.x_m, self.y_m, seg_dx, seg_dy, inv_len_sq)))
        object.__setattr__(self, "_windows", {})

    def __reduce__(self) -> tuple[object, tuple[object, ...]]:
        # a memoryview cannot be pickled: rebuild the path (and its views) from its arrays
        return _unpickle_path, (self.x_m, self.y_m, self.s_m, self.heading_rad,
                                self.curvature_1pm, self.speed_mps, self.curvature_half_window_m,
                                self.point_scatter_m, self._seg_len_m)

    @classmethod
    def from_points(cls, x_m: Sequence[float] | np.ndarray, y_m: Sequence[float] | np.ndarray,
                    speed_mps: Sequence[float] | np.ndarray | None = None, *,
                    curvature_half_window_m: float | None = None,
                    min_length_m: float = MIN_PATH_LENGTH_M) -> ReferencePath:
        """Validate the points and compute arc length, heading and curvature, with the
        heading fit's half-width ``curvature_half_window_m`` [m] (None: chosen from the
        points' scatter, :mod:`controller.law.path_scatter`).

        Raises ValueError naming the offending point (0-based) for non-finite values, a
        coordinate beyond +-``MAX_COORDINATE_M``, a point equal to its predecessor, a negative
        speed, fewer than 3 points or a length below ``min_length_m``.
        """
        x = np.asarray(x_m, dtype=float)
        y = np.asarray(y_m, dtype=float)
        v = None if speed_mps is None else np.asarray(speed_mps, dtype=float)
        if x.ndim != 1 or y.shape != x.shape or (v is not None and v.shape != x.shape):
            raise ValueError("x_m, y_m (and speed_mps) must be 1-D arrays of equal length, got "
                             f"shapes {x.shape}, {y.shape}"
                             + ("" if v is None else f", {v.shape}"))
        return build_path(x, y, v, [f"point {i}" for i in range(x.size)],
                      curvature_half_window_m, min_length_m)

    @functools.cached_property  # read every cycle; the arrays are read-only
    def length_m(self) -> float:
        """Total arc length [m]."""
        return float(self.s_m[-1])

    @property
    def point_count(self) -> int:
        return int(self.x_m.size)

    def index_at_s(self, s_m: float) -> int:
        """The segment holding arc length ``s_m`` (clamped to the path), for use as a hint."""
        j = int(np.searchsorted(self.s_m, s_m, side="right")) - 1
        return min(max(j, 0), self.point_count - 2)

    def sample(self, s_m: float) -> PathSample:
        """Position, heading, curvature and speed at arc length ``s_m`` (linear in s).

        Raises ValueError if ``s_m`` is not finite or outside [0, length_m].
        """
        if not math.isfinite(s_m) or s_m < 0.0 or s_m > self.length_m:
            raise ValueError(f"s_m must lie in [0, {self.length_m}] m, got {s_m!r}")
        j = self.index_at_s(s_m)
        t = (s_m - self.s_m[j]) / self._seg_len_m[j]
        return PathSample(
            index=j, s_m=float(s_m),
            x_m=_lerp(self.x_m, j, t), y_m=_lerp(self.y_m, j, t),
            heading_rad=wrap_angle_rad(_lerp(self.heading_rad, j, t)),
            curvature_1pm=_lerp(self.curvature_1pm, j, t),
            speed_mps=None if self.speed_mps is None else _lerp(self.speed_mps, j, t),
        )

    def project(self, x_m: float, y_m: float, hint_index: int | None = None,
                window_m: float = PROJECTION_WINDOW_M) -> Projection:
        """Nearest point of the path to (x_m, y_m), searched around ``hint_index``.

        Args:
            x_m, y_m: the query point [m], local frame.
            hint_index: a segment index from an earlier projection (normally the last cycle's);
                None searches the whole path.
            window_m: the search extends this far in arc length [m] behind and ahead of the
                hint.

        The first call with a hint and a given ``window_m`` works out that width's window for
        every hint at once (a few milliseconds for 100,000 points) and keeps it; a node makes
        that call before its loop.

        Raises ValueError for a non-finite query point, a hint that is not a segment index of
        this path, or a non-positive window.
        """
        if not (math.isfinite(x_m) and math.isfinite(y_m)):
            raise ValueError(f"project: the query point must be finite, got ({x_m!r}, {y_m!r})")
        n_seg = self.point_count - 1
        if hint_index is None:
            j, t, raw_t = self._nearest(x_m, y_m, 0, n_seg)
            return self._projection(x_m, y_m, j, t, raw_t, True)
        self._check_hint(hint_index, window_m)
        lo, hi = self._window(int(hint_index), window_m)
        return self._windowed(x_m, y_m, lo, hi)

    def foot_near(self, x_m: float, y_m: float, hint_index: int,
                  window_m: float = PROJECTION_WINDOW_M) -> tuple[int, float, float]:
        """The nearest point of the path to (x_m, y_m) near segment ``hint_index``, as
        (segment index, clamped parameter t, raw parameter).

        It descends from the hint's segment to the neighbouring segment nearer to the query
        while there is one, then applies :meth:`project`'s tie rule (of the segments within
        ``TIE_TOLERANCE_M`` of the nearest, the first along the path) and its fallback (a
        nearest point on the window's boundary, heading out, means a whole-path search). Each
        segment's distance is computed as :meth:`project` computes it, so where the path
        passes the query once within the window (any road: the distance then falls and rises
        once along it) the answer is :meth:`project`'s, bit for bit, for the few segments
        walked, in plain float arithmetic instead of vector operations over the window. Where
        the path comes back within the window (a hairpin, a crossing) it is the nearest point
        of the pass the hint is on. A descent longer than ``MAX_DESCENT_SEGMENTS`` (a query far
        from its hint) returns :meth:`project`'s answer. The caller checks that the query is
        finite and the hint valid.
        """
        lo, hi = self._window(hint_index, window_m)
        rows = self._rows
        # The descent keeps segment j and its two neighbours (None outside the window): after a
        # step, the segment left becomes a neighbour and only the one beyond is new, so no
        # segment is worked out twice, and the one before j is at hand for the tie rule. Each
        # step takes the strictly nearer neighbour, the one before j if the two are as near.
        j = hint_index
        below = _segment_foot(rows, x_m, y_m, lo, hi, j - 1)
        here = _segment_foot(rows, x_m, y_m, lo, hi, j)
        above = _segment_foot(rows, x_m, y_m, lo, hi, j + 1)
        nearest = here[2]
        for _ in range(MAX_DESCENT_SEGMENTS):
            if below is not None and below[2] < nearest and (above is None
                                                             or not above[2] < below[2]):
                j -= 1
                below, here, above = _segment_foot(rows, x_m, y_m, lo, hi, j - 1), below, here
            elif above is not None and above[2] < nearest:
                j += 1
                below, here, above = here, above, _segment_foot(rows, x_m, y_m, lo, hi, j + 1)
            else:
                break
            nearest = here[2]
        else:
            return self._or_full_scan(x_m, y_m, self._nearest(x_m, y_m, lo, hi), lo, hi)[:3]
        t, raw, _ = here
        while below is not None and below[2] <= nearest + TIE_TOLERANCE_M:
            j -= 1
            t, raw, _ = below
            below = _segment_foot(rows, x_m, y_m, lo, hi, j - 1)
        if self._window_failed(j, raw, lo, hi):
            return self._nearest(x_m, y_m, 0, self.point_count - 1)
        return j, t, raw

    def beyond_end(self, index: int, raw_t: float) -> bool:
        """Whether a nearest point (segment ``index``, raw parameter) lies past the path's last
        point: the foot is then the end point, and the query is beyond the path."""
        return raw_t > 1.0 and index == self.point_count - 2  # the rare condition first

    def foot(self, index: int, t: float) -> tuple[float, float]:
        """The point at parameter t of segment ``index`` [m], as :meth:`project` places it."""
        x, y = self._rows[0], self._rows[1]  # Python floats: the same operations as numpy's
        ax, ay = x[index], y[index]
        return ax + t * (x[index + 1] - ax), ay + t * (y[index + 1] - ay)

    def _check_hint(self, hint_index: object, window_m: float) -> None:
        n_seg = self.point_count - 1
        if (isinstance(hint_index, bool) or not isinstance(hint_index, int | np.integer)
                or not 0 <= hint_index < n_seg):
            raise ValueError(f"project: hint_index must be an int in [0, {n_seg - 1}], "
                             f"got {hint_index!r}")
        if not (math.isfinite(window_m) and window_m > 0.0):
            raise ValueError(f"project: window_m must be finite and positive, got {window_m!r}")

    def _window(self, hint_index: int, window_m: float) -> tuple[int, int]:
        """The segments [lo, hi) within ``window_m`` of the hint's start, the hint included."""
        bounds = self._windows.get(window_m)
        if bounds is None:
            # every hint's window at once, kept per window width: a cycle then only looks up
            n_seg = self.point_count - 1
            start = self.s_m[:-1]
            lo = np.maximum(np.searchsorted(self.s_m, start - window_m, side="right") - 1, 0)
            hi = np.minimum(np.searchsorted(self.s_m, start + window_m, side="left") + 1, n_seg)
            hints = np.arange(n_seg)
            bounds = (np.minimum(lo, hints).tolist(), np.maximum(hi, hints + 1).tolist())
            if len(self._windows) >= _WINDOW_CACHE_ENTRIES:
                self._windows.clear()
            self._windows[window_m] = bounds
        return bounds[0][hint_index], bounds[1][hint_index]

    def _window_failed(self, j: int, raw_t: float, lo: int, hi: int) -> bool:
        """The window's nearest point lies on its boundary, heading out: the car left it."""
        return (j == lo and raw_t < 0.0 and lo > 0) or (
            j == hi - 1 and raw_t > 1.0 and hi < self.point_count - 1)

    def _windowed(self, x: float, y: float, lo: int, hi: int) -> Projection:
        j, t, raw_t, full_scan = self._or_full_scan(x, y, self._nearest(x, y, lo, hi), lo, hi)
        return self._projection(x, y, j, t, raw_t, full_scan)

    def _or_full_scan(self, x: float, y: float, found: tuple[int, float, float], lo: int,
                      hi: int) -> tuple[int, float, float, bool]:
        """``found`` in window [lo, hi), or the whole path's nearest point where the window's
        lies on its boundary, heading out; and whether the whole path was searched."""
        j, t, raw_t = found
        if self._window_failed(j, raw_t, lo, hi):
            return (*self._nearest(x, y, 0, self.point_count - 1), True)
        return j, t, raw_t, False

    def _nearest(self, x: float, y: float, lo: int, hi: int) -> tuple[int, float, float]:
        """Segment in [lo, hi) nearest to (x, y): its index, clamped and raw parameter t."""
        px, py = x - self.x_m[lo:hi], y - self.y_m[lo:hi]
        dx, dy = self._seg_dx[lo:hi], self._seg_dy[lo:hi]
        raw = (px * dx + py * dy) * self._inv_len_sq[lo:hi]
        t = np.minimum(np.maximum(raw, 0.0), 1.0)
        ex, ey = px - t * dx, py - t * dy
        # Of (nearly) equal minima, as on coinciding laps, take the first along the path.
        dist = np.sqrt(ex * ex + ey * ey)
        k = int(np.argmax(dist <= dist.min() + TIE_TOLERANCE_M))
        return lo + k, float(t[k]), float(raw[k])

    def _projection(self, x: float, y: float, j: int, t: float, raw_t: float,
                    full_scan: bool) -> Projection:
        ax, ay = self.x_m[j], self.y_m[j]
        dx, dy = self.x_m[j + 1] - ax, self.y_m[j + 1] - ay
        fx, fy = ax + t * dx, ay + t * dy
        distance = math.hypot(x - fx, y - fy)
        # The side is that of the segment's own line: exact inside a segment, and at a vertex
        # the side of the segment the foot was found on.
        cross = dx * (y - ay) - dy * (x - ax)
        side = 1.0 if cross > 0.0 else -1.0 if cross < 0.0 else 0.0
        n_seg = self.point_count - 1
        off_end = (j == 0 and raw_t < 0.0) or (j == n_seg - 1 and raw_t > 1.0)
        return Projection(
            index=j,
            s_m=float(self.s_m[j] + t * self._seg_len_m[j]),
            x_m=float(fx), y_m=float(fy),
            heading_rad=wrap_angle_rad(_lerp(self.heading_rad, j, t)),
            curvature_1pm=_lerp(self.curvature_1pm, j, t),
            lateral_error_m=side * distance,
            speed_mps=None if self.speed_mps is None else _lerp(self.speed_mps, j, t),
            off_end=off_end,
            full_scan=full_scan,
        )


def build_path(x: np.ndarray, y: np.ndarray, v: np.ndarray | None, labels: list[str],
               half_window_m: float | None, min_length_m: float,
               source: str = "path") -> ReferencePath:
    """The checked path of points x, y [m] and speeds v [m/s] (or None); ``labels`` name each
    point in a ValueError (``file:line`` for a path file). ``half_window_m`` [m]: the heading
    fit's, or None to choose it from the points' scatter (at least CURVATURE_HALF_WINDOW_M)."""
    if half_window_m is not None and not (math.isfinite(half_window_m) and half_window_m >= 0.0):
        raise ValueError(f"curvature_half_window_m must be finite and >= 0, got {half_window_m!r}")
    if not (math.isfinite(min_length_m) and min_length_m >= 0.0):
        raise ValueError(f"min_length_m must be finite and >= 0, got {min_length_m!r}")
    columns = [("x_m", x), ("y_m", y)] + ([] if v is None else [("speed_mps", v)])
    for name, values in columns:
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            raise ValueError(f"{labels[bad[0]]}: {name} is not finite: {values[bad[0]]!r}")
    for name, values in columns[:2]:
        bad = np.flatnonzero(np.abs(values) > MAX_COORDINATE_M)
        if bad.size:
            raise ValueError(f"{labels[bad[0]]}: {name} is beyond +-{MAX_COORDINATE_M:g} m: "
                             f"{values[bad[0]]!r}")
    if v is not None:
        bad = np.flatnonzero(v < 0.0)
        if bad.size:
            raise ValueError(f"{labels[bad[0]]}: speed_mps is negative: {v[bad[0]]!r}")
    if x.size < 3:
        where = labels[-1] if labels else source
        raise ValueError(f"{where}: a path needs at least 3 points, got {x.size}")
    seg_len = np.hypot(np.diff(x), np.diff(y))
    dup = np.flatnonzero(seg_len < DUPLICATE_TOLERANCE_M)
    if dup.size:
        k = dup[0]
        raise ValueError(f"{labels[k + 1]}: point repeats the previous point ({labels[k]}): "
                         f"({x[k + 1]!r}, {y[k + 1]!r})")
    s = np.concatenate(([0.0], np.cumsum(seg_len)))
    if s[-1] < min_length_m:
        raise ValueError(f"{labels[-1]}: path is {s[-1]:.6g} m long, shorter than the minimum "
                         f"{min_length_m:.6g} m")
    scatter = point_scatter_m(x, y)
    if half_window_m is None:
        half_window_m = fit_half_window_m(scatter, CURVATURE_HALF_WINDOW_M)
        keep = thinned(x, y, scatter)
        if 3 <= keep.size < x.size:  # points crowding their scatter dropped
            x, y = x[keep], y[keep]
            v = None if v is None else v[keep]
            seg_len = np.hypot(np.diff(x), np.diff(y))
            s = np.concatenate(([0.0], np.cumsum(seg_len)))
    heading, curvature = _heading_and_curvature(x, y, s, seg_len, half_window_m)
    arrays = [x.copy(), y.copy(), s, heading, curvature, seg_len] + (
        [] if v is None else [v.copy()])
    for a in arrays:
        a.setflags(write=False)
    return ReferencePath(x_m=arrays[0], y_m=arrays[1], s_m=s, heading_rad=heading,
                         curvature_1pm=curvature, speed_mps=None if v is None else arrays[6],
                         curvature_half_window_m=float(half_window_m), point_scatter_m=scatter,
                         _seg_len_m=seg_len)


def _heading_and_curvature(x: np.ndarray, y: np.ndarray, s: np.ndarray, seg_len: np.ndarray,
                           half_window_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Windowed least-squares line through the unwrapped segment headings (module docstring)."""
    theta = np.unwrap(np.arctan2(np.diff(y), np.diff(x)))
    mid = s[:-1] + 0.5 * seg_len
    n_seg = theta.size
    idx = np.arange(s.size)
    lo = np.searchsorted(mid, s - half_window_m, side="left")
    hi = np.searchsorted(mid, s + half_window_m, side="right")
    # Always include the two segments adjacent to the point; at an end point, its segment and
    # the next one, so that the end points get a slope too.
    lo = np.minimum(lo, np.clip(idx - 1, 0, n_seg - 2))
    hi = np.maximum(hi, np.clip(idx + 1, 2, n_seg))
    # Sums over [lo, hi) from float64 prefix sums, moments taken about the point's own s. The
    # rounding error of the second moment grows like 1e-16 * length^2, negligible against the
    # window's own moment (~ half_window^2) for any path shorter than thousands of kilometres.
    u = mid
    c0 = np.concatenate(([0.0], np.cumsum(np.ones(n_seg))))
    c1 = np.concatenate(([0.0], np.cumsum(u)))
    c2 = np.concatenate(([0.0], np.cumsum(u * u)))
    ct = np.concatenate(([0.0], np.cumsum(theta)))
    cut = np.concatenate(([0.0], np.cumsum(u * theta)))
    n = c0[hi] - c0[lo]
    su = c1[hi] - c1[lo] - n * s
    suu = (c2[hi] - c2[lo]) - 2.0 * s * (c1[hi] - c1[lo]) + n * s * s
    st = ct[hi] - ct[lo]
    sut = (cut[hi] - cut[lo]) - s * st
    denom = n * suu - su * su
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = np.where(denom > 0.0, (n * sut - su * st) / denom, 0.0)
    heading = (st - slope * su) / n
    heading.setflags(write=False)
    slope.setflags(write=False)
    return heading, slope


def _unpickle_path(x_m: np.ndarray, y_m: np.ndarray, s_m: np.ndarray, heading_rad: np.ndarray,
                   curvature_1pm: np.ndarray, speed_mps: np.ndarray | None,
                   curvature_half_window_m: float, point_scatter_m: float,
                   seg_len_m: np.ndarray) -> ReferencePath:
    """A pickled ReferencePath, read-only again (pickle does not keep the flag)."""
    for a in (x_m, y_m, s_m, heading_rad, curvature_1pm, seg_len_m, speed_mps):
        if a is not None:
            a.setflags(write=False)
    return ReferencePath(x_m, y_m, s_m, heading_rad, curvature_1pm, speed_mps,
                         curvature_half_window_m, point_scatter_m, seg_len_m)


def _segment_foot(rows: tuple[memoryview, ...], x_m: float, y_m: float, lo: int, hi: int,
                  k: int) -> tuple[float, float, float] | None:
    """(clamped t, raw t, distance [m]) of the nearest point of segment k to (x_m, y_m), or None
    if k lies outside the window [lo, hi); ``rows`` is ``ReferencePath._rows``.

    The operations of ReferencePath._nearest in its order, on Python floats instead of numpy
    vectors, so the bits are the same. A module function, not a closure in foot_near: with a
    closure made on every call foot_near took 26,000 instructions instead of 20,000 (CPython
    3.11, callgrind), and it runs on the latency path."""
    if not lo <= k < hi:
        return None
    x0, y0, dx, dy, inv = rows
    px, py = x_m - x0[k], y_m - y0[k]
    dxk, dyk = dx[k], dy[k]
    raw = (px * dxk + py * dyk) * inv[k]
    # min(max(raw, 0.0), 1.0) without two builtin calls: the same value for every float (NaN
    # and -0.0 pass through unchanged in both)
    t = 0.0 if raw < 0.0 else 1.0 if raw > 1.0 else raw
    ex, ey = px - t * dxk, py - t * dyk
    return t, raw, math.sqrt(ex * ex + ey * ey)


def _lerp(values: np.ndarray, j: int, t: float) -> float:
    return float(values[j] + t * (values[j + 1] - values[j]))
