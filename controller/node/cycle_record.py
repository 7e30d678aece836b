"""What one control cycle decided (:class:`CycleRecord`): the record the node's status frame,
its ``--internals`` JSON lines and the harness's ``/controller/internals`` topic are made of."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from controller.law.limiter import LimitedCommand
from controller.law.mpc_result import MpcResult
from controller.node.modes import FaultReason, Mode, ModeState

#: what a cycle decided, as the node keeps it from the command to the record (the values as
#: they were then): time [s], mode, the limited command, the request, feedback and preview
#: [rad], speed [m/s], curvature [1/m], disturbance [m/s^2], the MPC's result, the measured
#: wheel angle [rad]
Decision = tuple[float, ModeState, LimitedCommand, float, float, float, float, float, float,
                 MpcResult | None, float]


def decision_fields(decision: Decision) -> dict[str, object]:
    """The :class:`CycleRecord` fields a :data:`Decision` holds (all but the estimate and
    what the law learns)."""
    (now_s, state, command, requested, feedback, preview, speed, curvature, disturbance,
     result, measured) = decision
    finite = isinstance(requested, int | float) and math.isfinite(requested)
    return {"time_s": now_s, "mode": state.mode, "reason": state.reason,
            "enabled": state.mode.steering, "command": command,
            "requested_rad": float(requested) if finite else math.nan,
            "feedback_rad": feedback, "preview_rad": preview, "speed_mps": speed,
            "curvature_1pm": curvature, "disturbance_mps2": disturbance, "mpc": result,
            "measured_rad": measured}


@dataclass(frozen=True)
class CycleRecord:
    """What one cycle decided, for the status frame, the log and the harness."""

    time_s: float
    mode: Mode
    reason: FaultReason
    enabled: bool
    command: LimitedCommand
    requested_rad: float
    feedback_rad: float
    preview_rad: float
    speed_mps: float
    curvature_1pm: float
    estimate: np.ndarray
    covariance_diag: np.ndarray
    disturbance_mps2: float
    mpc: MpcResult | None
    #: the measured road-wheel angle the cycle had [rad] (NaN before the first)
    measured_rad: float = math.nan
    #: the actuator dead time the law compensates [s] (the online estimate; NaN for a law
    #: without one)
    dead_time_s: float = math.nan
    #: the pose's latency the node takes the poses with [s] (the belief, then the online
    #: estimate)
    pose_latency_s: float = math.nan
    #: the pose heading's bias the node takes off every heading [rad] (0, or the online
    #: estimate)
    heading_bias_rad: float = math.nan
    #: the car's understeer gradient the law's model is scaled to [rad/(m/s^2)] (the online
    #: estimate; NaN for a law without one)
    understeer_gradient_rad_per_mps2: float = math.nan
    #: the understeer gradient of the car the law's model is of [rad/(m/s^2)]: the configured
    #: car's, or the one the law has moved its model to (NaN before the first cycle)
    model_understeer_gradient_rad_per_mps2: float = math.nan
    #: the yaw inertia of the car the law's model is of [kg m^2] (NaN before the first cycle)
    model_yaw_inertia_kgm2: float = math.nan

    def as_dict(self) -> dict[str, object]:
        """The record as JSON-ready values (the harness's /controller/internals topic and the
        ``--internals`` JSON lines). JSON has no NaN: a non-finite number, alone or in a list,
        becomes None (null)."""
        m = self.mpc
        row: dict[str, object] = {
            "time_s": self.time_s, "mode": self.mode.name, "reason": self.reason.name,
            "enabled": int(self.enabled), "command_rad": self.command.angle_rad,
            "requested_rad": self.requested_rad, "feedback_rad": self.feedback_rad,
            "preview_rad": self.preview_rad, "speed_mps": self.speed_mps,
            "curvature_1pm": self.curvature_1pm, "estimate": self.estimate.tolist(),
            "covariance_diag": self.covariance_diag.tolist(),
            "disturbance_mps2": self.disturbance_mps2, "measured_rad": self.measured_rad,
            "dead_time_s": self.dead_time_s, "pose_latency_s": self.pose_latency_s,
            "heading_bias_rad": self.heading_bias_rad,
            "understeer_gradient_rad_per_mps2": self.understeer_gradient_rad_per_mps2,
            "model_understeer_gradient_rad_per_mps2":
                self.model_understeer_gradient_rad_per_mps2,
            "model_yaw_inertia_kgm2": self.model_yaw_inertia_kgm2,
            "solver_status": "not_run" if m is None else m.status.value,
            "fallback": int(m is not None and m.fallback),
            "iterations": 0 if m is None else m.iterations,
            "solve_time_s": 0.0 if m is None else m.solve_time_s,
            "wall_time_s": 0.0 if m is None else m.wall_time_s,
            "active": [] if m is None else [int(v) for v in asdict(m.active).values()],
            "slack": [] if m is None else list(asdict(m.slack).values()),
            "tube_margin": [] if m is None else list(asdict(m.tube_margin).values()),
            "nominal_inputs": [] if m is None else [float(u) for u in m.nominal_inputs],
        }
        return {k: ([_finite_or_none(x) for x in v] if isinstance(v, list)
                    else _finite_or_none(v) if isinstance(v, float) else v)
                for k, v in row.items()}


def _finite_or_none(x: float) -> float | None:
    """``x``, or None for NaN and infinity (JSON has neither)."""
    return x if math.isfinite(x) else None
