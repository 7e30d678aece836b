"""Multi-point preview feed-forward (paper eqs. 26-35) and the output combination (eq. 36).

Preview points. Point i lies K_i d ahead of the centre of gravity along the car's heading psi:

    x_pp_i = x + K_i d cos(psi),   y_pp_i = y + K_i d sin(psi)       (eq. 34; sin for y, a
                                                                     Decision of EQUATIONS.md)

R_i, the reference point of preview point i, is the foot of the perpendicular from the preview
point to the reference path: its nearest point near the arc length s_cg + K_i d (s_cg that of the
centre of gravity), found by :meth:`controller.law.path.ReferencePath.foot_near` from the segment
there: the windowed projection's answer wherever the path passes once within the window, for
the work of a few segments; on a hairpin, the point on the pass ahead of the car. Its deviation
is the lateral offset of R_i in the car's frame (left positive), and the preview deviation their
weighted sum (eq. 35):

    e_i = (y_R_i - y_pp_i) cos(psi) - (x_R_i - x_pp_i) sin(psi),     o_ss = sum_i G_i e_i

Steering. On a steady circle of radius R the car's heading lies e_psi_ss = -T'/R off the tangent,
T' = lr - lf m Vx^2 / (2 Cr L) (eq. 28, axle stiffness 2 Cr), and a point D ahead deviates by
o(D) = D (D + 2 T') / (2 R) to first order in D/R (eqs. 29-31). Eq. 33 inverts that for one point
at D = d; for several points this module uses the same inversion with the weighted sum

    delta_circless = (L + Kv Vx^2) * 2 o_ss / sum_i G_i d_i (d_i + 2 T'),   d_i = K_i d,

which is eq. 33 exactly for a single point, makes the G_i a pure weighting (their scale drops
out), and gives delta_ss of ``controller.law.model`` on any circle. Kv = m (lr 2Cr - lf 2Cf) /
(L 2Cf 2Cr) is the understeer gradient.

**Decision** (beyond EQUATIONS.md): eq. 33 as printed has m (lf Cf - lr Cr) / (L Cf Cr) where the
derivation from eqs. 27-31 gives m Vx^2 (lf Cf - lr Cr) / (L Cf Cr); without Vx^2 the term has
units s^2/m, not m, so the Vx^2 is restored here. With it the preview steering on a circle is
delta_ss = L kappa + Kv Vx^2 kappa (Rajamani eq. 3.15), as the tests check; without it, it is not.

Accuracy. The inversion is first order in d_i / R: on a circle the preview under-steers by a
relative amount below (d_i / R)^2, about 3 % on R = 100 m with the default points, under 1 % for
R >= 200 m (the tests check the bound).

The sum in the denominator must be positive: at high speed T' < 0 and a preview point closer than
-2 T' to the car sits inside the circle it should indicate. :func:`preview_gain_rad_per_m` refuses
parameters for which the sum is not positive at the given speed.
"""

from __future__ import annotations

import functools
import math
import numbers
from dataclasses import dataclass
from typing import NamedTuple

from controller.law.model import VehicleParams
from controller.law.path import PROJECTION_WINDOW_M, Projection, ReferencePath

#: the most preview points a config may ask for (eq. 36 uses three)
MAX_PREVIEW_POINTS = 20


@dataclass(frozen=True)
class PreviewParams:
    """The preview points of eqs. 34-35.

    Attributes:
        distance_m: d, the look-ahead distance unit [m].
        multipliers: K_i, preview point i lies K_i * d ahead of the centre of gravity [-].
        weights: G_i, the weight of point i in o_ss [-]; only their ratios matter.
        window_m: half-width of the projection window that finds R_i [m].

    Defaults: three points, as eq. 35a lists, at 8, 16 and 24 m, weighted 0.5, 0.3, 0.2 (the
    nearest point most). That is 0.5-1.4 s of look-ahead at 60 km/h and 0.4-1.1 s at 80 km/h,
    the span over which the 50 m transitions of the lane change develop, and the farthest point
    stays short of the next transition. With these defaults the preview alone, closed around the
    linear error model with one 20 ms sample of delay, is stable at every scheduled speed from
    3 to 40 m/s (a test checks it). The paper gives no values.
    """

    distance_m: float = 8.0
    multipliers: tuple[float, ...] = (1.0, 2.0, 3.0)
    weights: tuple[float, ...] = (0.5, 0.3, 0.2)
    window_m: float = PROJECTION_WINDOW_M

    def __post_init__(self) -> None:
        if not (_is_real(self.distance_m) and self.distance_m > 0.0):
            raise ValueError(f"PreviewParams.distance_m must be finite and positive, got "
                             f"{self.distance_m!r}")
        if not (_is_real(self.window_m) and self.window_m > 0.0):
            raise ValueError(f"PreviewParams.window_m must be finite and positive, got "
                             f"{self.window_m!r}")
        if not isinstance(self.multipliers, tuple) or not isinstance(self.weights, tuple):
            raise ValueError("PreviewParams.multipliers and weights must be tuples")
        if len(self.multipliers) > MAX_PREVIEW_POINTS:
            raise ValueError(f"PreviewParams: at most {MAX_PREVIEW_POINTS} preview points, got "
                             f"{len(self.multipliers)}")
        if len(self.multipliers) == 0 or len(self.multipliers) != len(self.weights):
            raise ValueError(f"PreviewParams: need one weight per multiplier and at least one "
                             f"point, got {len(self.multipliers)} multipliers and "
                             f"{len(self.weights)} weights")
        for i, k in enumerate(self.multipliers):
            if not (_is_real(k) and k > 0.0):
                raise ValueError(f"PreviewParams.multipliers[{i}] must be finite and positive, "
                                 f"got {k!r}")
        for i, g in enumerate(self.weights):
            if not (_is_real(g) and g >= 0.0):
                raise ValueError(f"PreviewParams.weights[{i}] must be finite and >= 0, got {g!r}")
        if sum(self.weights) <= 0.0:
            raise ValueError("PreviewParams.weights must not all be zero")

    @property
    def point_count(self) -> int:
        return len(self.multipliers)

    @functools.cached_property
    def distances_m(self) -> tuple[float, ...]:
        """d_i = K_i d, the distance of each preview point ahead of the centre of gravity [m].

        Worked out once per instance (it is read every cycle, on the latency path); the
        instance is frozen, so the value cannot go stale."""
        return tuple(k * self.distance_m for k in self.multipliers)


class PreviewResult(NamedTuple):
    """The feed-forward of one cycle.

    Attributes:
        steering_rad: delta_circless, front road-wheel angle [rad], left positive.
        deviation_m: o_ss, the weighted preview deviation [m].
        point_errors_m: e_i of each preview point [m], left positive.
        reference_indices: the path segment of each R_i.
        cg_index: the path segment of the centre of gravity's projection; the hint for the
            next cycle.
        off_end: some preview point lies beyond the end of the path (its R_i is the end point,
            so the feed-forward no longer describes the road ahead).
    """

    steering_rad: float
    deviation_m: float
    point_errors_m: tuple[float, ...]
    reference_indices: tuple[int, ...]
    cg_index: int
    off_end: bool


def preview_lead_m(vehicle: VehicleParams, speed_mps: float) -> float:
    """T' = lr - lf m Vx^2 / (2 Cr L) [m], the steady-state ratio Vy / r of eq. 28."""
    _check_speed(speed_mps)
    return vehicle.cg_to_rear_m - (vehicle.cg_to_front_m * vehicle.mass_kg * speed_mps**2
                                   / (2.0 * vehicle.cornering_stiffness_rear_npr
                                      * vehicle.wheelbase_m))


@dataclass(frozen=True)
class PreviewGain:
    """delta_circless / o_ss of one vehicle and one set of preview points, as a function of the
    speed (:meth:`rad_per_m`): its speed-independent factors worked out once, each with the
    formula's own operations in its order, so that the gain keeps its bits. A node builds it
    at start-up, since the gain is needed every cycle, on the latency path.

    Attributes:
        lr_m: lr [m].
        lf_mass_kgm: lf m [kg m].
        lead_divisor_nmpr: 2 Cr L [N m/rad], of T'.
        lr_plus_lf_m: lr + lf [m].
        mass_kg: m [kg].
        stiffness_moment_nmpr: lf 2Cf - lr 2Cr [N m/rad].
        stiffness_product: L 2Cr 2Cf [N^2 m/rad^2].
        weighted_distances: (G_i d_i [m], d_i [m]) of each preview point.
    """

    lr_m: float
    lf_mass_kgm: float
    lead_divisor_nmpr: float
    lr_plus_lf_m: float
    mass_kg: float
    stiffness_moment_nmpr: float
    stiffness_product: float
    weighted_distances: tuple[tuple[float, float], ...]

    @classmethod
    def of(cls, vehicle: VehicleParams, params: PreviewParams | None = None) -> PreviewGain:
        """The gain of ``vehicle`` with the preview points ``params`` (the defaults if None)."""
        p = _DEFAULT_PARAMS if params is None else params
        m, L = vehicle.mass_kg, vehicle.wheelbase_m
        lf, lr = vehicle.cg_to_front_m, vehicle.cg_to_rear_m
        cf2 = 2.0 * vehicle.cornering_stiffness_front_npr
        cr2 = 2.0 * vehicle.cornering_stiffness_rear_npr
        return cls(lr_m=lr, lf_mass_kgm=lf * m,
                   lead_divisor_nmpr=2.0 * vehicle.cornering_stiffness_rear_npr * L,
                   lr_plus_lf_m=lr + lf, mass_kg=m, stiffness_moment_nmpr=lf * cf2 - lr * cr2,
                   stiffness_product=L * cr2 * cf2,
                   weighted_distances=tuple(
                       (g * d, d) for g, d in zip(p.weights, p.distances_m, strict=True)))

    def rad_per_m(self, speed_mps: float) -> float:
        """delta_circless / o_ss at ``speed_mps`` [rad/m] (eq. 33 generalised; module
        docstring).

        Raises ValueError if the speed is not finite and positive, or if sum_i G_i d_i (d_i +
        2 T') is not positive at this speed (preview points too close for it).
        """
        _check_speed(speed_mps)
        # T' (preview_lead_m), the numerator and the sum, with the same operations in the same
        # order as written out in full: lr - lf m Vx^2 / (2 Cr L), 2 (lr + lf - m Vx^2 (lf 2Cf
        # - lr 2Cr) / (L 2Cr 2Cf)) and sum_i (G_i d_i) (d_i + 2 T')
        v2 = speed_mps**2
        t_lead = self.lr_m - self.lf_mass_kgm * v2 / self.lead_divisor_nmpr
        numerator = 2.0 * (self.lr_plus_lf_m - self.mass_kg * v2 * self.stiffness_moment_nmpr
                           / self.stiffness_product)
        two_t_lead = 2.0 * t_lead
        # summed left to right from 0.0 as sum() sums floats on CPython 3.11 (the same bits;
        # 3.12's sum() compensates, this loop does not), in this frame, not a generator's
        denominator = 0.0
        for gd, d in self.weighted_distances:
            denominator += gd * (d + two_t_lead)
        if denominator <= 0.0:
            raise ValueError(
                f"preview: at speed_mps={speed_mps!r} T'={t_lead:.3f} m, and "
                f"sum G_i d_i (d_i + 2 T') = {denominator:.3g} m^2 is not positive; move the "
                f"preview points (PreviewParams.distance_m, multipliers) beyond "
                f"{-2.0 * t_lead:.2f} m")
        return numerator / denominator


def preview_gain_rad_per_m(vehicle: VehicleParams, speed_mps: float,
                           params: PreviewParams) -> float:
    """delta_circless / o_ss at ``speed_mps`` [rad/m] (eq. 33 generalised; module docstring):
    :meth:`PreviewGain.rad_per_m` of ``vehicle`` and ``params``.

    Raises ValueError if the speed is not finite and positive, or if sum_i G_i d_i (d_i + 2 T')
    is not positive at this speed (preview points too close for it).
    """
    return PreviewGain.of(vehicle, params).rad_per_m(speed_mps)


def preview_hints(path: ReferencePath, cg: Projection,
                  params: PreviewParams | None = None) -> tuple[int, ...]:
    """The path segment at s_cg + K_i d of each preview point, where the search for R_i
    starts: it depends on the centre of gravity's projection only, so a caller that has it
    early (the node, when the pose's position arrives) finds them before the heading
    completes the pose."""
    p = _DEFAULT_PARAMS if params is None else params
    return tuple(path.index_at_s(cg.s_m + d) for d in p.distances_m)


def preview_steering(x_m: float, y_m: float, psi_rad: float, speed_mps: float,
                     path: ReferencePath, vehicle: VehicleParams,
                     params: PreviewParams | None = None,
                     hint_index: int | None = None,
                     cg: Projection | None = None,
                     hints: tuple[int, ...] | None = None,
                     gain: PreviewGain | None = None) -> PreviewResult:
    """delta_circless from the pose of the centre of gravity (eqs. 33-35).

    Args:
        x_m, y_m: centre of gravity in the path's local frame [m].
        psi_rad: heading [rad], counter-clockwise from +x.
        speed_mps: longitudinal speed Vx [m/s], > 0.
        path: the reference path.
        vehicle: the controller's vehicle parameters (Cf, Cr per tyre).
        params: the preview points; defaults if omitted.
        hint_index: the centre of gravity's path segment from the last cycle (``cg_index`` of
            the last result), or None for a full search.
        cg: the projection of (x_m, y_m) on ``path`` when the caller has it already (the node
            projects every pose once); then ``hint_index`` is not used.
        hints: :func:`preview_hints` of ``cg``, when the caller has them already.
        gain: :meth:`PreviewGain.of` ``vehicle`` and ``params``, when the caller has it
            already (a node builds it once); worked out from them if omitted.

    Raises ValueError for a non-finite pose, a bad speed or hint, or preview points too close
    for the speed (see :func:`preview_gain_rad_per_m`).
    """
    p = _DEFAULT_PARAMS if params is None else params
    if not (math.isfinite(x_m) and math.isfinite(y_m) and math.isfinite(psi_rad)):
        raise ValueError(f"preview: the pose (x_m, y_m, psi_rad) must be finite, got ({x_m!r}, "
                         f"{y_m!r}, {psi_rad!r})")
    gain_rad_per_m = (PreviewGain.of(vehicle, p) if gain is None else gain).rad_per_m(speed_mps)
    if cg is None:
        cg = path.project(x_m, y_m, hint_index, p.window_m)
    if hints is None:
        hints = preview_hints(path, cg, p)
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    errors: list[float] = []
    indices: list[int] = []
    off_end = False
    # o_ss = sum_i G_i e_i, summed left to right from 0.0 as in preview_gain_rad_per_m
    deviation = 0.0
    for d, g, hint in zip(p.distances_m, p.weights, hints, strict=True):
        x_pp, y_pp = x_m + d * c, y_m + d * s
        j, t, raw_t = path.foot_near(x_pp, y_pp, hint, p.window_m)
        x_ref, y_ref = path.foot(j, t)
        e = (y_ref - y_pp) * c - (x_ref - x_pp) * s
        errors.append(e)
        deviation += g * e
        indices.append(j)
        off_end = off_end or path.beyond_end(j, raw_t)
    return PreviewResult(steering_rad=gain_rad_per_m * deviation, deviation_m=deviation,
                         point_errors_m=tuple(errors), reference_indices=tuple(indices),
                         cg_index=cg.index, off_end=off_end)


@dataclass(frozen=True)
class SteeringBlend:
    """lambda_1, lambda_2 of eq. 36: delta = lambda_1 delta_feedback + lambda_2 delta_circless.

    Defaults 0.7 and 0.3. They sum to 1 because both terms equal delta_ss when the car circles
    exactly on a constant-radius path (delta_feedback = delta_ss + K (..) + dd_0 with zero
    deviations, delta_circless by construction), so any pair summing to 1 keeps steady cornering
    unbiased and a pair that does not adds a steady-state error the feedback must then fight.
    The feedback term dominates because the tube guarantee is about the input the MPC plans:
    the preview's share is applied outside the QP, an extra input it does not know of. The
    paper gives no values; these are a starting point for the harness to compare.
    """

    feedback_weight: float = 0.7
    preview_weight: float = 0.3

    def __post_init__(self) -> None:
        for name in ("feedback_weight", "preview_weight"):
            value = getattr(self, name)
            if not (_is_real(value) and value >= 0.0):
                raise ValueError(f"SteeringBlend.{name} must be finite and >= 0, got {value!r}")
        if self.feedback_weight + self.preview_weight <= 0.0:
            raise ValueError("SteeringBlend: feedback_weight and preview_weight are both zero")


def blend_steering(feedback_rad: float, circless_rad: float,
                   blend: SteeringBlend | None = None) -> float:
    """Eq. 36 [rad]. A non-finite term gives a non-finite result on purpose: the final limiter
    (``controller.law.limiter``) turns it into a safe command, and nothing here hides the fault."""
    b = SteeringBlend() if blend is None else blend
    return b.feedback_weight * feedback_rad + b.preview_weight * circless_rad


def _check_speed(speed_mps: float) -> None:
    if not (_is_real(speed_mps) and speed_mps > 0.0):
        raise ValueError(f"preview: speed_mps must be finite and positive, got {speed_mps!r}")


def _is_real(value: object) -> bool:
    if type(value) is float:  # the common case, without the ABC check
        return math.isfinite(value)
    return (isinstance(value, numbers.Real) and not isinstance(value, bool)
            and math.isfinite(value))


#: The preview points used when none are given: one instance (so its distances are worked out
#: once), made here, after the validation it calls.
_DEFAULT_PARAMS = PreviewParams()
