"""A country road drawn at random: straights, clothoids and arcs (pure numpy; no bus, no files).

The road is laid in curvature along its arc length s, as roads are designed: a straight
lead-in, then curves begun over ``length_m`` after it, each a clothoid (the curvature linear in
s) from the curvature the road has to the curve's, an arc held at it, and, for half of them, a
clothoid back to straight and a straight; then a clothoid of 60 m back to straight and a
straight lead-out.
A curve's curvature is a lateral acceleration over the speed squared, drawn uniform in
[0.25, 1] times ``peak_lateral_acceleration_mps2``, so that the road asks the same of the car
at every speed (tighter at 50 km/h than at 100, as roads are), its radius never below
``min_radius_m`` (at walking pace the road asks less); the next curve turns the other
way with probability 0.7 (an S-bend), else the same way. The curvature is continuous, the
heading and the position its integrals (trapezoids on the spacing). Frame as in
:mod:`controller.law.path`: the road starts at the origin heading +x.
"""

from __future__ import annotations

import numpy as np

from controller.law.path import CURVATURE_HALF_WINDOW_M, ReferencePath
from hil.geometry import PATH_SPACING_M, require_non_negative, require_positive

#: the lengths [m] drawn for each curve's pieces, uniform on these ranges
CLOTHOID_M = (15.0, 60.0)
ARC_M = (10.0, 80.0)
STRAIGHT_M = (0.0, 40.0)
#: a curve's lateral acceleration as a fraction of the road's peak, uniform on this range
DEMAND_SHARE = (0.25, 1.0)
#: the probability that the next curve turns the other way
REVERSAL_PROBABILITY = 0.7


def winding_road_curvature(seed: int, speed_mps: float, length_m: float = 600.0,
                           peak_lateral_acceleration_mps2: float = 3.3,
                           lead_in_m: float = 60.0, lead_out_m: float = 120.0,
                           min_radius_m: float = 15.0, spacing_m: float = PATH_SPACING_M,
                           ) -> tuple[np.ndarray, np.ndarray]:
    """The road of the module docstring drawn from ``seed`` (an integer >= 0) for a car at
    ``speed_mps`` [m/s]: its arc length s [m] and curvature kappa [1/m] at each sample. A new
    curve begins until ``lead_in_m + length_m`` [m] are laid; the road then goes on by that
    curve's pieces, a clothoid of 60 m back to straight and ``lead_out_m``."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    require_positive(speed_mps=speed_mps, length_m=length_m, spacing_m=spacing_m,
                     peak_lateral_acceleration_mps2=peak_lateral_acceleration_mps2,
                     min_radius_m=min_radius_m)
    require_non_negative(lead_in_m=lead_in_m, lead_out_m=lead_out_m)
    rng = np.random.default_rng(seed)
    pieces: list[np.ndarray] = [np.zeros(max(1, round(lead_in_m / spacing_m)))]

    def ramp(start: float, end: float, metres: float) -> np.ndarray:
        n = max(2, round(metres / spacing_m))
        return np.linspace(start, end, n + 1)[1:]

    def held(value: float, metres: float) -> np.ndarray:
        return np.full(round(metres / spacing_m), value)

    turn = 1.0 if rng.random() < 0.5 else -1.0
    now = 0.0
    while sum(p.size for p in pieces) * spacing_m < lead_in_m + length_m:
        kappa = turn * min(rng.uniform(*DEMAND_SHARE) * peak_lateral_acceleration_mps2
                           / speed_mps**2, 1.0 / min_radius_m)
        clothoid = rng.uniform(*CLOTHOID_M)
        pieces += [ramp(now, kappa, clothoid), held(kappa, rng.uniform(*ARC_M))]
        now = kappa
        if rng.random() < 0.5:
            pieces += [ramp(now, 0.0, clothoid), held(0.0, rng.uniform(*STRAIGHT_M))]
            now = 0.0
        if rng.random() < REVERSAL_PROBABILITY:
            turn = -turn
    pieces += [ramp(now, 0.0, CLOTHOID_M[1]), held(0.0, lead_out_m)]
    curvature = np.concatenate(pieces)
    return np.arange(curvature.size) * spacing_m, curvature


def winding_road(seed: int, speed_mps: float, length_m: float = 600.0,
                 peak_lateral_acceleration_mps2: float = 3.3, lead_in_m: float = 60.0,
                 lead_out_m: float = 120.0, min_radius_m: float = 15.0,
                 spacing_m: float = PATH_SPACING_M,
                 curvature_half_window_m: float = CURVATURE_HALF_WINDOW_M) -> ReferencePath:
    """The road of :func:`winding_road_curvature` as a reference path (its points)."""
    s, kappa = winding_road_curvature(seed, speed_mps, length_m, peak_lateral_acceleration_mps2,
                                      lead_in_m, lead_out_m, min_radius_m, spacing_m)
    ds = np.diff(s)
    heading = np.concatenate(([0.0], np.cumsum((kappa[1:] + kappa[:-1]) / 2 * ds)))
    cos, sin = np.cos(heading), np.sin(heading)
    x = np.concatenate(([0.0], np.cumsum((cos[1:] + cos[:-1]) / 2 * ds)))
    y = np.concatenate(([0.0], np.cumsum((sin[1:] + sin[:-1]) / 2 * ds)))
    return ReferencePath.from_points(x, y, curvature_half_window_m=curvature_half_window_m)
