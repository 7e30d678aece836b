"""The car's pose as the node assembles it from its two frames: PosePosition, then PoseHeading
with the same alive counter.

The position is projected onto the reference path when it arrives (off the latency path: in
the preview's window, since the preview takes this projection as its centre of gravity's, and
the preview points' starting segments, which depend on it alone, are found then too); the
pose is complete when its heading comes. A pose taken some time before it arrives (the
localisation's latency) is where the car was then: the car is placed on the path ahead of its
projection by the distance covered since (the node passes it), which is where the road's
curvature is read. Times are the node's clock [s], positions in the path's frame [m], the
heading [rad].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.law.path import Projection, ReferencePath
from controller.law.path_scatter import reference_noise
from controller.law.preview import PreviewParams, preview_hints

#: PoseHeading.PoseStatus of a pose the localisation does not vouch for
POSE_STATUS_INVALID = 0


@dataclass(frozen=True)
class PosePosition:
    """A pose's first half: its counter, position, time and projection, where the search
    for each preview point's R_i starts (:func:`controller.law.preview.preview_hints`), and the
    car's arc length [m] on the path when it arrived and the path's curvature there [1/m]."""

    counter: int
    x_m: float
    y_m: float
    t_s: float
    projection: Projection
    preview_hints: tuple[int, ...]
    arc_length_m: float
    curvature_1pm: float


class PoseInput:
    """The latest complete pose (``xy_psi`` at ``time_s``, its ``projection``, ``preview_hints``
    and ``status``, the car's ``arc_length_m`` and the path's ``curvature_1pm`` there), the half
    waiting for its heading, and whether a pose completed since the cycle last took one
    (``new``)."""

    def __init__(self, path: ReferencePath, preview: PreviewParams) -> None:
        self.path = path
        self._preview = preview
        self.status = POSE_STATUS_INVALID
        self.xy_psi: tuple[float, float, float] | None = None
        self.time_s: float | None = None
        self.projection: Projection | None = None
        self.preview_hints: tuple[int, ...] | None = None
        self.arc_length_m = 0.0
        self.curvature_1pm = 0.0
        """The path's curvature at the car [1/m] (0 before the first pose)."""
        self.new = False
        self._hint: int | None = None
        self._position: PosePosition | None = None
        #: what the path's own points add to an error measured against it [m, rad]
        self._reference_noise = reference_noise(path.point_scatter_m,
                                                path.curvature_half_window_m,
                                                float(np.median(np.diff(path.s_m))))

    def error_stds(self, lateral_m: float, heading_rad: float) -> tuple[float, float]:
        """The standard deviations [m, rad] of the lateral and heading errors of a pose whose
        own are these: with the noise of the path they are measured against (a recorded
        track's scatter, :func:`controller.law.path_scatter.reference_noise`), independent of
        the pose's, added in quadrature."""
        path_m, path_rad = self._reference_noise
        return math.hypot(lateral_m, path_m), math.hypot(heading_rad, path_rad)

    def position(self, counter: int, x_m: float, y_m: float, t_s: float,
                 ahead_m: float = 0.0) -> PosePosition:
        """Take a pose's first half, the car ``ahead_m`` [m] along the path from where the
        pose was taken; returns it, projected onto the path."""
        proj = self.path.project(x_m, y_m, self._hint, self._preview.window_m)
        s_m, curvature = proj.s_m, proj.curvature_1pm
        if ahead_m > 0.0:
            s_m = min(s_m + ahead_m, self.path.length_m)
            curvature = self.path.sample(s_m).curvature_1pm
        self._position = PosePosition(counter, x_m, y_m, t_s, proj,
                                      preview_hints(self.path, proj, self._preview), s_m,
                                      curvature)
        return self._position

    def drop_position(self) -> None:
        """Forget the half waiting for its heading (it was refused)."""
        self._position = None

    def heading(self, counter: int, heading_rad: float, status: int) -> PosePosition | None:
        """Complete the pose with its heading; the half it completes, or None for a heading
        without its half (another counter, or none waiting), which is not a pose."""
        pos = self._position
        if pos is None or pos.counter != counter:
            return None
        self._position = None
        self.status = status
        self._hint = pos.projection.index
        self.projection = pos.projection
        self.preview_hints = pos.preview_hints
        self.arc_length_m, self.curvature_1pm = pos.arc_length_m, pos.curvature_1pm
        self.xy_psi = (pos.x_m, pos.y_m, heading_rad)
        self.time_s = pos.t_s
        self.new = True
        return pos

    def forget_times(self) -> None:
        """Forget what was taken on a clock that stepped back: the half waiting and the last
        pose's time (its place on the path stays)."""
        self._position = None
        self.time_s = None
        self.new = False
