"""What a node's steering law is: one object per profile that turns a cycle's inputs into the
request the final limiter gates (:mod:`controller.law.paper_steering`,
:mod:`controller.law.lookahead_steering`).

Frames and units: the error state of :mod:`controller.law.model` ([e_y, de_y, e_psi, de_psi]
[m, m/s, rad, rad/s], then the disturbance d [m/s^2] when the filter has it), angles at the road
wheel [rad], times on the node's clock [s]. After the error state come the filter's
disturbances [m/s^2], each entering de_y/dt: none, d (tyre-force mismatch and bank lumped), or
d (the tyres', felt by the accelerometer) and b (the bank's gravity, not felt).
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np

from controller.law.model import VehicleParams
from controller.law.mpc_result import MpcResult
from controller.law.path import Projection, ReferencePath


class CycleInputs(NamedTuple):
    """One ACTIVE cycle's inputs, as the node has them at ``now_s``.

    ``state`` and ``covariance`` are the filter's: 4 error rows, then ``disturbance_rows``
    disturbances (0, 1 or 2, see the module docstring); the covariance only for a law that
    ``uses_covariance``, else None. ``projection`` is the pose's on ``path`` and
    ``pose_xy_psi`` the pose (x, y [m], heading [rad]), ``preview_hints`` its preview points'
    starting segments; ``arc_length_m`` is the car's arc length on ``path`` and
    ``curvature_1pm`` the path's curvature there [1/m] (the projection's, ahead by the distance
    covered in the pose's latency; 0 before the first pose); ``steer_rad`` the measured wheel
    angle received at ``steer_time_s``; ``last_command_rad`` the last command sent.
    """

    now_s: float
    state: np.ndarray
    covariance: np.ndarray | None
    disturbance_rows: int
    speed_mps: float
    path: ReferencePath
    projection: Projection | None
    pose_xy_psi: tuple[float, float, float] | None
    preview_hints: tuple[int, ...] | None
    arc_length_m: float
    curvature_1pm: float
    steer_rad: float
    steer_time_s: float
    last_command_rad: float

    @property
    def disturbance_mps2(self) -> float:
        """The whole disturbance on de_y/dt [m/s^2]: the disturbance rows' sum (0 without)."""
        if self.disturbance_rows == 0:
            return 0.0
        return float(self.state[4:4 + self.disturbance_rows].sum())

    @property
    def bank_mps2(self) -> float:
        """The bank's share of it [m/s^2] (0 unless the filter has the bank's row)."""
        return float(self.state[5]) if self.disturbance_rows == 2 else 0.0


class SteeringDecision(NamedTuple):
    """What the law decided: the request [rad] (before the limiter), its feedback and preview
    shares [rad] (NaN where the law has none), the disturbance it used [m/s^2], the MPC's
    result, the requests to hold if an input is lost [rad], and whether the preview failed."""

    requested_rad: float
    feedback_rad: float
    preview_rad: float
    disturbance_mps2: float
    result: MpcResult
    plan_hold: list[float]
    preview_failed: bool = False


class SteeringLaw(Protocol):
    """The steering law of one profile (no bus, no clock)."""

    #: whether :meth:`decide` reads ``CycleInputs.covariance`` (copying it costs a cycle time)
    uses_covariance: bool
    #: the actuator dead time [s] the law compensates now (NaN for a law without one)
    dead_time_s: float
    #: the car's understeer gradient [rad/(m/s^2)] the law's model is scaled to now (NaN for a
    #: law whose model is its configured car)
    understeer_gradient_rad_per_mps2: float

    def prepare(self, speeds_mps: list[float] | None = None) -> int:
        """Build the offline design of these speeds (default: the whole grid) before the
        loop; returns how many speed points are built."""
        ...

    @property
    def designs(self) -> dict:
        """The offline design built so far: grid speed [m/s] -> the profile's design
        dataclass (what :mod:`controller.law.design_cache` writes)."""
        ...

    def add_designs(self, designs: dict) -> int:
        """Take a design built before (a design file) instead of building it; returns how
        many speed points the law has then."""
        ...

    def covers(self, speed_mps: float) -> bool:
        """Whether a speed point serves ``speed_mps``."""
        ...

    def reset(self) -> None:
        """Forget the plan (and what the actuator still has to apply): steering stopped."""
        ...

    def sent(self, t_s: float, command_rad: float) -> None:
        """A command the actuator follows left at ``t_s``."""
        ...

    def decide(self, inputs: CycleInputs) -> SteeringDecision:
        """The cycle's request."""
        ...

    def observe(self, steer_rad: float, steer_time_s: float, following: bool) -> None:
        """The wheel angle [rad] measured at ``steer_time_s`` and whether the actuator follows
        the commands now, given after the cycle's command has gone out (what the law learns
        from it, off the latency path; :attr:`model_vehicle` may change in it, and the caller
        then moves its filter's model with it)."""
        ...

    def wheel_angle_at(self, now_s: float, measured_rad: float, measured_at_s: float) -> float:
        """The road-wheel angle [rad] at ``now_s`` as the law's actuator model has it, from
        one measured at ``measured_at_s`` (the measurement itself for a law without one)."""
        ...

    def observe_motion(self, now_s: float, speed_mps: float, yaw_rate_radps: float,
                       lateral_acceleration_mps2: float, wheel_rad: float) -> None:
        """The car's motion at ``now_s``: speed [m/s], yaw rate [rad/s], the accelerometer's
        lateral acceleration [m/s^2] and the road-wheel angle then [rad], in every mode (what
        the law learns of the car from it; a change of the model's car it leads to is made
        in :meth:`observe`)."""
        ...

    def model_wheel_angle(self, speed_mps: float, wheel_rad: float) -> float:
        """The EPS's road-wheel angle [rad] as the law's prediction model takes it (the
        filter's input): the same for a law whose model is the car's and whose EPS has no
        offset from the wheel."""
        ...

    @property
    def model_vehicle(self) -> VehicleParams:
        """The car the law's prediction model is of now, which the filter's model follows
        (the configured car, or one the law has learnt)."""
        ...
