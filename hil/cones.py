"""Cone courses: the ISO 3888-1 layout, the lines through its gates (the centreline, and the
smoothest line inside the cones) and the cones a car's footprint strikes (pure numpy; no bus,
no files). Frame as in :mod:`hil.geometry`.

ISO 3888-1 double lane change (:func:`iso3888_1_layout`), as this module reads the standard
(ISO 3888-1:2018, Table 1; w the vehicle width without mirrors [m]):

    section  length  width            note
    1        15 m    1.1 w + 0.25     entry lane, centred on y = 0
    2        30 m    (no cones)       lane change
    3        25 m    1.2 w + 0.25     lane offset 3.5 m to the left
    4        25 m    (no cones)       lane change back
    5        15 m    1.3 w + 0.25     exit lane
    6        15 m    1.3 w + 0.25     exit lane (same limits as section 5)

The lane offset of 3.5 m is taken between the right-hand limits of sections 1 and 3, and
sections 1, 5 and 6 share their right-hand limit, so the centre of section 3 lies
3.5 + (1.2 w - 1.1 w) / 2 m left of that of section 1. Other readings of the standard's figure
(offset between centrelines, or from section 1's centre to section 3's right limit, as Project
Chrono's demo has it) are one parameter away: ``lane_offset_m`` is that distance. A section-3
width of w + 1 belongs to ISO 3888-2 (the obstacle-avoidance track, 12/13.5/11/12.5/12 m), not
to part 1. The track limits are tangent to the cones' base circles, so each cone's centre lies
one base radius outside its limit; cones stand at both ends of every limit and evenly between,
at most ``cone_spacing_m`` apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.law.path import CURVATURE_HALF_WINDOW_M, ReferencePath
from hil.geometry import (
    PATH_SPACING_M,
    LateralProfile,
    Transition,
    require_non_negative,
    require_positive,
)


@dataclass(frozen=True)
class Corridor:
    """A gated section: the car must stay between y_right_m and y_left_m over [x_start, x_end]."""

    name: str
    x_start_m: float
    x_end_m: float
    y_right_m: float
    y_left_m: float

    @property
    def width_m(self) -> float:
        return self.y_left_m - self.y_right_m

    @property
    def centre_y_m(self) -> float:
        return 0.5 * (self.y_left_m + self.y_right_m)

    @property
    def length_m(self) -> float:
        return self.x_end_m - self.x_start_m


@dataclass(frozen=True, eq=False)
class ConeLayout:
    """Corridors and the cones that mark them.

    Attributes:
        corridors: the gated sections, in increasing x.
        cones_xy_m: (n, 2) cone centres [m].
        cone_corridor: (n,) index into ``corridors`` of each cone's section.
        cone_base_radius_m: radius of a cone's base circle [m].
        vehicle_width_m: the width the layout was made for [m].
    """

    corridors: tuple[Corridor, ...]
    cones_xy_m: np.ndarray
    cone_corridor: np.ndarray
    cone_base_radius_m: float
    vehicle_width_m: float

    @property
    def cone_count(self) -> int:
        return int(self.cones_xy_m.shape[0])


def iso3888_1_layout(vehicle_width_m: float, x_start_m: float = 50.0,
                     lane_offset_m: float = 3.5, cone_base_radius_m: float = 0.15,
                     cone_spacing_m: float = 5.0) -> ConeLayout:
    """The ISO 3888-1 track (module docstring) for a car ``vehicle_width_m`` wide.

    Args:
        vehicle_width_m: w [m], the car's width.
        x_start_m: where section 1 begins [m]; the default leaves 50 m of approach.
        lane_offset_m: distance from the right-hand limit of section 1 to that of section 3 [m].
        cone_base_radius_m: the cones' base radius [m]; 0.15 m is a 300 mm base, the usual
            base of the >= 500 mm cones the standard asks for.
        cone_spacing_m: largest distance between neighbouring cones along a limit [m].
    """
    require_positive(vehicle_width_m=vehicle_width_m, lane_offset_m=lane_offset_m,
                      cone_base_radius_m=cone_base_radius_m, cone_spacing_m=cone_spacing_m)
    if not math.isfinite(x_start_m):
        raise ValueError(f"x_start_m must be finite, got {x_start_m!r}")
    w = vehicle_width_m
    width_1, width_3, width_5 = 1.1 * w + 0.25, 1.2 * w + 0.25, 1.3 * w + 0.25
    right = -0.5 * width_1
    x1 = x_start_m
    x3 = x1 + 15.0 + 30.0
    x5 = x3 + 25.0 + 25.0
    corridors = (
        Corridor("section 1", x1, x1 + 15.0, right, right + width_1),
        Corridor("section 3", x3, x3 + 25.0, right + lane_offset_m,
                 right + lane_offset_m + width_3),
        Corridor("section 5", x5, x5 + 15.0, right, right + width_5),
        Corridor("section 6", x5 + 15.0, x5 + 30.0, right, right + width_5),
    )
    cones: list[tuple[float, float]] = []
    owner: list[int] = []
    for k, c in enumerate(corridors):
        count = max(2, math.ceil(c.length_m / cone_spacing_m - 1e-9) + 1)
        for x in np.linspace(c.x_start_m, c.x_end_m, count):
            for y in (c.y_right_m - cone_base_radius_m, c.y_left_m + cone_base_radius_m):
                # Sections 5 and 6 share a boundary line: their common end cone stands once.
                if not any(abs(x - cx) < 1e-9 and abs(y - cy) < 1e-9 for cx, cy in cones):
                    cones.append((float(x), float(y)))
                    owner.append(k)
    xy = np.array(cones)
    xy.setflags(write=False)
    idx = np.array(owner)
    idx.setflags(write=False)
    return ConeLayout(corridors, xy, idx, cone_base_radius_m, vehicle_width_m)


def iso3888_1_centreline(layout: ConeLayout, lead_out_m: float = 70.0,
                         shape: str = "quintic") -> LateralProfile:
    """A reference through the corridor centres: straight from x = 0 through section 1, a
    transition over all of section 2 to section 3's centre, held through section 3, a transition
    over section 4 to section 5's centre, held to ``lead_out_m`` past section 6."""
    by_name = {c.name: c for c in layout.corridors}
    try:
        s1, s3, s5, s6 = (by_name[f"section {i}"] for i in (1, 3, 5, 6))
    except KeyError as exc:
        raise ValueError(f"iso3888_1_centreline: layout has no {exc.args[0]}") from None
    if s1.x_start_m < 0.0:
        raise ValueError("iso3888_1_centreline: section 1 must start at x >= 0")
    require_non_negative(lead_out_m=lead_out_m)
    change = Transition(s1.x_end_m, s3.x_start_m - s1.x_end_m, s1.centre_y_m, s3.centre_y_m)
    back = Transition(s3.x_end_m, s5.x_start_m - s3.x_end_m, s3.centre_y_m, s5.centre_y_m)
    return LateralProfile(0.0, s6.x_end_m + lead_out_m, s1.centre_y_m, (change, back), shape)


def corridor_line(layout: ConeLayout, vehicle_length_m: float, *, margin_m: float = 0.15,
                  lead_out_m: float = 70.0, spacing_m: float = PATH_SPACING_M,
                  jerk_weight_m2: float = 10.0) -> ReferencePath:
    """A line through the corridors that a driver would take: the smoothest one that keeps the
    car ``margin_m`` [m] inside every corridor.

    The lateral offset y(x) at ``spacing_m`` minimises sum (d2y)^2 + ``jerk_weight_m2`` sum
    (d3y)^2, d2y and d3y its second and third derivatives along x (curvature and its rate in
    the small-angle form: the line's headings stay within a few degrees), subject to y within
    each corridor's limits less half the layout's vehicle width and the margin, over the
    corridor extended by half ``vehicle_length_m`` at both ends (the car's body is in the gate
    before and after its centre). The line is held at the first corridor's centre from x = 0 to
    it, and within the last one's limits for ``lead_out_m`` after it. A QP of one variable per
    point, solved once by DAQP (dense, exact). Unlike the centreline, whose transitions span
    exactly the gaps between gates, this line starts turning inside a gate: on the ISO 3888-1
    layout at 60 km/h it asks for about 0.37 g where the centreline asks for 0.85 g, and for
    steering rates well inside the EPS's 15 deg/s where the centreline needs about 26 deg/s.
    """
    import daqp

    require_positive(vehicle_length_m=vehicle_length_m, spacing_m=spacing_m)
    require_non_negative(margin_m=margin_m, lead_out_m=lead_out_m,
                          jerk_weight_m2=jerk_weight_m2)
    corridors = layout.corridors
    if not corridors or corridors[0].x_start_m < 0.0:
        raise ValueError("corridor_line: the layout needs corridors starting at x >= 0")
    x = np.arange(0.0, corridors[-1].x_end_m + lead_out_m + spacing_m / 2, spacing_m)
    n = x.size
    lower, upper = np.full(n, -np.inf), np.full(n, np.inf)
    inset = layout.vehicle_width_m / 2 + margin_m
    reach = vehicle_length_m / 2
    for c in corridors:
        if c.width_m < 2 * inset:
            raise ValueError(f"corridor_line: {c.name} is {c.width_m:.3f} m wide, narrower than "
                             f"the car and its margins ({2 * inset:.3f} m)")
        inside = (x >= c.x_start_m - reach) & (x <= c.x_end_m + reach)
        lower[inside] = np.maximum(lower[inside], c.y_right_m + inset)
        upper[inside] = np.minimum(upper[inside], c.y_left_m - inset)
    if np.any(lower > upper):
        raise ValueError("corridor_line: overlapping corridors leave no room for the car")
    first, last = corridors[0], corridors[-1]
    lead_in = x <= first.x_start_m - reach
    lower[lead_in] = upper[lead_in] = first.centre_y_m
    lead_out = x >= last.x_end_m
    lower[lead_out] = np.maximum(lower[lead_out], last.y_right_m + inset)
    upper[lead_out] = np.minimum(upper[lead_out], last.y_left_m - inset)
    d2 = _difference_matrix(n, (1.0, -2.0, 1.0)) / spacing_m**2
    d3 = _difference_matrix(n, (-1.0, 3.0, -3.0, 1.0)) / spacing_m**3
    # lines (y'' = 0) cost nothing: a regularisation far below a micrometre keeps H definite
    cost = d2.T @ d2 + jerk_weight_m2 * (d3.T @ d3) + 1e-9 * np.eye(n)
    free = 1e6  # [m]: no limit outside the gates
    y, _, flag, _ = daqp.solve(cost, np.zeros(n), np.zeros((0, n)),
                               np.where(np.isfinite(upper), upper, free),
                               np.where(np.isfinite(lower), lower, -free))
    if flag not in (1, 2) or not np.all(np.isfinite(y)):
        raise ValueError(f"corridor_line: the QP was not solved (DAQP exit flag {flag})")
    return ReferencePath.from_points(x, np.clip(y, lower, upper),
                                     curvature_half_window_m=CURVATURE_HALF_WINDOW_M)


def _difference_matrix(n: int, stencil: tuple[float, ...]) -> np.ndarray:
    """The (n - len + 1, n) matrix of a finite-difference stencil along n points."""
    m = n - len(stencil) + 1
    out = np.zeros((m, n))
    for j, c in enumerate(stencil):
        out[np.arange(m), np.arange(m) + j] = c
    return out


def footprint_corners(x_m: np.ndarray, y_m: np.ndarray, psi_rad: np.ndarray, length_m: float,
                      width_m: float, centre_ahead_m: float = 0.0) -> np.ndarray:
    """Corners of the car's rectangle along a trajectory: (n, 4, 2) [m].

    Args:
        x_m, y_m, psi_rad: the trajectory of a reference point (normally the centre of
            gravity) and the heading, each (n,).
        length_m, width_m: the car's overall length and width [m].
        centre_ahead_m: how far the rectangle's centre lies ahead of the reference point along
            the heading [m] (for the centre of gravity: half the length minus the rear
            overhang minus lr).

    Corners in order front-left, front-right, rear-right, rear-left.
    """
    require_positive(length_m=length_m, width_m=width_m)
    x, y, psi = (np.asarray(a, dtype=float) for a in (x_m, y_m, psi_rad))
    c, s = np.cos(psi), np.sin(psi)
    cx, cy = x + centre_ahead_m * c, y + centre_ahead_m * s
    half_l, half_w = 0.5 * length_m, 0.5 * width_m
    local = ((half_l, half_w), (half_l, -half_w), (-half_l, -half_w), (-half_l, half_w))
    corners = np.empty((*x.shape, 4, 2))
    for k, (lx, ly) in enumerate(local):
        corners[..., k, 0] = cx + lx * c - ly * s
        corners[..., k, 1] = cy + lx * s + ly * c
    return corners


@dataclass(frozen=True)
class ConeStrikes:
    """Which cones the footprint touched.

    Attributes:
        count: number of distinct cones struck (a cone counts once, however long it is touched).
        cone_indices: indices into ``ConeLayout.cones_xy_m`` of the struck cones, ascending.
        first_sample: for each struck cone, the first trajectory sample that touched it.
    """

    count: int
    cone_indices: tuple[int, ...]
    first_sample: tuple[int, ...]


def cone_strikes_from_corners(layout: ConeLayout, corners_m: np.ndarray) -> ConeStrikes:
    """Cones whose base circle the car's (convex) footprint overlaps at some sample.

    ``corners_m`` is (n, 4, 2), the corners of a convex quadrilateral in order around it (either
    direction), as :func:`footprint_corners` gives. A cone is struck when its centre lies inside
    the footprint or within ``cone_base_radius_m`` of one of its edges. Between samples nothing
    is interpolated: at 20 ms and 25 m/s the car moves 0.5 m per sample against a 4-5 m long
    footprint, so a cone it passes over is inside it for several samples.
    """
    corners = _checked_corners(corners_m)
    cones = layout.cones_xy_m
    r = layout.cone_base_radius_m
    first = np.full(cones.shape[0], -1)
    chunk = 2048
    for start in range(0, corners.shape[0], chunk):
        hit = _touching(corners[start:start + chunk], cones, r)  # (n_chunk, n_cones)
        any_hit = hit.any(axis=0)
        new = any_hit & (first < 0)
        first[new] = start + np.argmax(hit[:, new], axis=0)
    struck = np.flatnonzero(first >= 0)
    return ConeStrikes(count=int(struck.size), cone_indices=tuple(int(i) for i in struck),
                       first_sample=tuple(int(first[i]) for i in struck))


def corridors_left(layout: ConeLayout, corners_m: np.ndarray) -> tuple[int, ...]:
    """Indices of the corridors the footprint left (or missed) at some sample.

    A corridor is left when a corner whose x lies within the corridor's length has its y
    outside the corridor's limits, as a gate test on the wheels would judge it. Cones count
    touches; this catches a car that passes a section beside its cones.
    """
    corners = _checked_corners(corners_m)
    left: list[int] = []
    for k, c in enumerate(layout.corridors):
        x, y = corners[..., 0], corners[..., 1]
        within = (x >= c.x_start_m) & (x <= c.x_end_m)
        if np.any(within & ((y < c.y_right_m) | (y > c.y_left_m))):
            left.append(k)
    return tuple(left)


def cone_strikes(layout: ConeLayout, x_m: np.ndarray, y_m: np.ndarray, psi_rad: np.ndarray,
                 length_m: float, width_m: float, centre_ahead_m: float = 0.0) -> ConeStrikes:
    """Cone strikes of a trajectory of a reference point and heading (see
    :func:`footprint_corners` for the arguments)."""
    return cone_strikes_from_corners(
        layout, footprint_corners(x_m, y_m, psi_rad, length_m, width_m, centre_ahead_m))


def _checked_corners(corners_m: np.ndarray) -> np.ndarray:
    corners = np.asarray(corners_m, dtype=float)
    if corners.ndim != 3 or corners.shape[1:] != (4, 2):
        raise ValueError(f"corners_m must have shape (n, 4, 2), got {corners.shape}")
    if not np.all(np.isfinite(corners)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(corners), axis=(1, 2)))[0])
        raise ValueError(f"corners_m[{bad}] is not finite")
    return corners


def _touching(corners: np.ndarray, cones: np.ndarray, radius: float) -> np.ndarray:
    """(n, m) bool: footprint n overlaps the disc of cone m."""
    a = corners[:, None, :, :]                       # (n, 1, 4, 2) edge starts
    b = np.roll(corners, -1, axis=1)[:, None, :, :]  # (n, 1, 4, 2) edge ends
    p = cones[None, :, None, :]                      # (1, m, 1, 2)
    ab = b - a
    ap = p - a
    cross = ab[..., 0] * ap[..., 1] - ab[..., 1] * ap[..., 0]   # (n, m, 4)
    inside = np.all(cross >= 0.0, axis=-1) | np.all(cross <= 0.0, axis=-1)
    t = np.clip(np.sum(ap * ab, axis=-1) / np.sum(ab * ab, axis=-1), 0.0, 1.0)
    closest = a + t[..., None] * ab
    dist_sq = np.sum((p - closest) ** 2, axis=-1)
    return inside | np.any(dist_sq <= radius * radius, axis=-1)
