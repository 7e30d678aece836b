"""The plant's true poses against the reference path: one projection and one on-path rule.

Shared by the report (:func:`hil.harness.truth_arrays`, :func:`hil.harness.judged_mask`) and the
identification of W from recordings (:mod:`controller.identify.residuals`, which imports this
lazily: controller does not depend on hil).
"""

from __future__ import annotations

import numpy as np

from controller.law.path import ReferencePath

#: a sample within this far of the path's end does not count as on the path [m]
END_MARGIN_M = 1.0


def project_poses(path: ReferencePath, x_m: np.ndarray, y_m: np.ndarray, yaw_rad: np.ndarray
                  ) -> dict[str, np.ndarray]:
    """The projections of a run's poses (in time order, each searched near the last one's foot):
    ``e_y_m``, ``e_psi_rad``, ``s_m``, ``curvature_1pm`` (at the foot) and ``off_end``."""
    n = len(x_m)
    out = {name: np.empty(n) for name in ("e_y_m", "e_psi_rad", "s_m", "curvature_1pm")}
    off_end = np.zeros(n, dtype=bool)
    hint = None
    for i, (x, y, psi) in enumerate(zip(x_m, y_m, yaw_rad, strict=True)):
        p = path.project(float(x), float(y), hint)
        hint = p.index
        out["e_y_m"][i] = p.lateral_error_m
        out["e_psi_rad"][i] = p.heading_error_rad(float(psi))
        out["s_m"][i] = p.s_m
        out["curvature_1pm"][i] = p.curvature_1pm
        off_end[i] = p.off_end
    out["off_end"] = off_end
    return out


def on_path(path: ReferencePath, s_m: np.ndarray, off_end: np.ndarray) -> np.ndarray:
    """The samples on the reference path: after its start, more than :data:`END_MARGIN_M`
    before its end, not past it (the straight run-out past the end is not tracking)."""
    s = np.asarray(s_m, dtype=float)
    return (s > 0.0) & (s < path.length_m - END_MARGIN_M) & ~np.asarray(off_end, dtype=bool)
