"""The paper profile's steering law: the tube MPC of SAE 2019-01-0693 on the estimate, with the
multi-point preview blended in (eq. 36) and, offset-free, the estimated disturbance folded into
the steady state (Pannocchia & Rawlings)."""

from __future__ import annotations

import math

import numpy as np

from controller.law.estimator_model import disturbance_steady_state
from controller.law.model import VehicleParams, error_model, steady_state
from controller.law.mpc import TubeMpc
from controller.law.preview import (
    PreviewGain,
    PreviewParams,
    SteeringBlend,
    blend_steering,
    preview_steering,
)
from controller.law.steering_law import CycleInputs, SteeringDecision


class PaperSteering:
    """TubeMpc + preview blend (+ offset-free shift); see the module docstring.

    ``offset_free``: fold the filter's disturbance into the target (NodeConfig.offset_free);
    ``preview_in_qp``: let the QP rate-limit the blended command (NodeConfig.preview_in_qp).
    """

    uses_covariance = False
    #: the paper's law has no actuator model
    dead_time_s = math.nan
    understeer_gradient_rad_per_mps2 = math.nan

    def __init__(self, vehicle: VehicleParams, mpc: TubeMpc, preview: PreviewParams,
                 blend: SteeringBlend, *, offset_free: bool, preview_in_qp: bool) -> None:
        self.vehicle = vehicle
        self.mpc = mpc
        self.preview = preview
        self.blend = blend
        self.offset_free = offset_free
        self.preview_in_qp = preview_in_qp
        self._gain = PreviewGain.of(vehicle, preview)

    def prepare(self, speeds_mps: list[float] | None = None) -> int:
        self.mpc.prepare(speeds_mps)
        return len(self.mpc.build_times_s)

    @property
    def designs(self) -> dict:
        """The offline design built so far, per grid speed (for a design file)."""
        return self.mpc.designs

    def add_designs(self, designs: dict) -> int:
        """Take a design built before; returns how many speed points the law has then."""
        self.mpc.add_designs(designs)
        return len(self.mpc.designs)

    def covers(self, speed_mps: float) -> bool:
        return self.mpc.covers(speed_mps)

    def reset(self) -> None:
        self.mpc.reset()

    def sent(self, t_s: float, command_rad: float) -> None:
        """The paper's model has no actuator: nothing to keep."""

    def observe(self, steer_rad: float, steer_time_s: float, following: bool) -> None:
        """Nothing to learn: the paper's law has no actuator model."""

    def wheel_angle_at(self, now_s: float, measured_rad: float, measured_at_s: float) -> float:
        """No actuator model: the measured angle stands for the wheel's now."""
        return measured_rad

    def observe_motion(self, now_s: float, speed_mps: float, yaw_rate_radps: float,
                       lateral_acceleration_mps2: float, wheel_rad: float) -> None:
        """Nothing to learn: the paper's model is its configured car."""

    def model_wheel_angle(self, speed_mps: float, wheel_rad: float) -> float:
        """The paper's model takes the car's wheel angle as it is."""
        return wheel_rad

    @property
    def model_vehicle(self) -> VehicleParams:
        """The configured car: the paper's model learns nothing."""
        return self.vehicle

    def decide(self, inputs: CycleInputs) -> SteeringDecision:
        x = inputs.state[:4]
        shift_delta = 0.0
        disturbance = 0.0
        if self.offset_free and inputs.disturbance_rows:
            disturbance = inputs.disturbance_mps2
            x, shift_delta = self._offset_free_shift(x, disturbance, inputs)
        preview, preview_error = self._preview(inputs)
        failed = not math.isfinite(preview)
        # a failed preview: the feedback alone, at full weight, rather than 70 % of it
        blend = SteeringBlend(feedback_weight=1.0, preview_weight=0.0) if failed else self.blend
        feedforward = 0.0 if failed else blend.preview_weight * preview
        if self.preview_in_qp:
            # the QP rate-limits the blended command, preview share included (eq. 36)
            result = self.mpc.solve(x, inputs.speed_mps, inputs.curvature_1pm,
                                    inputs.last_command_rad,
                                    feedforward_rad=feedforward + blend.feedback_weight
                                    * shift_delta, feedback_weight=blend.feedback_weight)
        else:
            result = self.mpc.solve(x, inputs.speed_mps, inputs.curvature_1pm,
                                    inputs.last_command_rad)
        feedback = result.delta_feedback_rad + shift_delta
        requested = blend_steering(feedback, 0.0 if failed else preview, blend)
        # the plan to hold if an input is lost: the blended command the QP planned
        steady = result.steady_state.steering_rad + shift_delta
        weight = blend.feedback_weight  # (Python floats: tolist, not numpy scalars)
        hold = [weight * (steady + u) + feedforward for u in result.nominal_inputs.tolist()[1:]]
        return SteeringDecision(requested, feedback, preview, disturbance, result, hold,
                                preview_error)

    def _offset_free_shift(self, x: np.ndarray, d_mps2: float,
                           inputs: CycleInputs) -> tuple[np.ndarray, float]:
        """Shift the state by the change of the steady heading error and the command by that of
        the steady steering that the disturbance makes."""
        model = error_model(self.vehicle, max(inputs.speed_mps, 1.0))
        kappa = inputs.curvature_1pm
        plain = steady_state(model, kappa)
        with_d = disturbance_steady_state(model, kappa, d_mps2)
        shifted = x.copy()
        shifted[2] -= with_d.heading_error_rad - plain.heading_error_rad
        return shifted, with_d.steering_rad - plain.steering_rad

    def _preview(self, inputs: CycleInputs) -> tuple[float, bool]:
        """The preview's steering [rad] (NaN without a pose or where the preview fails), and
        whether it failed."""
        if inputs.pose_xy_psi is None:
            return math.nan, False
        x, y, psi = inputs.pose_xy_psi
        try:
            result = preview_steering(x, y, psi, inputs.speed_mps, inputs.path, self.vehicle,
                                      self.preview, cg=inputs.projection,
                                      hints=inputs.preview_hints, gain=self._gain)
        except ValueError:
            return math.nan, True
        return result.steering_rad, False
