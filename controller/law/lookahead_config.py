"""The tubesteer MPC's configuration: its horizon and inputs, weights, tube, limits, solver,
speed grid, tyre forecast, dead-time and understeer estimates (``[lookahead]`` of a controller
config; :mod:`controller.law.lookahead_mpc` is the MPC it configures)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from controller.law.dead_time_estimate import DeadTimeEstimateConfig
from controller.law.model import G_MPS2
from controller.law.mpc_config import PROFILE_TUBES, SpeedGrid, TubeKind
from controller.law.tyre_saturation import TyreSaturationConfig
from controller.law.understeer_estimate import UndersteerConfig

TUBES = PROFILE_TUBES["tubesteer"]


@dataclass(frozen=True)
class LookaheadWeights:
    """Q diagonal for z = [e_y, de_y, e_psi, de_psi, delta] in [1/m^2, s^2/m^2, 1/rad^2,
    s^2/rad^2, 1/rad^2], R on the command's deviation from the steady steering [1/rad^2],
    R_rate on its change per sample [1/rad^2], slack penalties per m/s^2 of a_y: the linear
    (exact) one above the a_y rows' multipliers of the hard QP, so that the slack is zero
    whenever the hard QP is feasible (10 is already exact on the paper scenarios; a much larger
    one only makes the QP badly scaled for OSQP), the quadratic one for the rest."""

    state_weights: tuple[float, float, float, float, float] = (1.0, 0.0, 1.0, 0.0, 0.0)
    input_weight: float = 3.0
    input_rate_weight: float = 100.0
    slack_linear_weight: float = 10.0
    slack_quadratic_weight: float = 1.0e2

    def __post_init__(self) -> None:
        if len(self.state_weights) != 5 or not all(_non_negative(q) for q in self.state_weights):
            raise ValueError("LookaheadWeights.state_weights must be 5 finite numbers >= 0, "
                             f"got {self.state_weights!r}")
        for f in fields(self)[1:]:
            value = getattr(self, f.name)
            if not _non_negative(value) or value == 0.0:
                raise ValueError(f"LookaheadWeights.{f.name} must be a finite number > 0, "
                                 f"got {value!r}")


#: the longest horizon a config may ask for: 2 s at 20 ms, beyond the road a car can see
MAX_HORIZON = 100


#: The top of the tubesteer profile's speed grid [m/s] (180 km/h; the paper profile's
#: ``[mpc.grid]`` keeps 40): the rigorous tube with the shipped W still exists there, leaving
#: a road of nearly no curvature (``tests/test_identify.py``), and the probabilistic one keeps
#: 0.1-0.6 m/s^2 of the 0.4 g.
TOP_SPEED_MPS = 50.0


@dataclass(frozen=True)
class LookaheadConfig:
    """The tubesteer MPC (see the module docstring): horizon N [stages] of ``sample_time_s``
    [s], an input for each of the first ``single_input_stages`` (at most N) and then one for
    each ``input_block_stages`` stages, weights, the tube and, for the probabilistic one, the
    ``quantile`` each a_y row holds with; the residual box W ``w_halfwidth``; the a_y bound
    [m/s^2], the angle [rad] and rate [rad/s] limits at the road wheel; the QP solver ("daqp" or
    "osqp") and its time limit per solve [s] (0: none); the speed grid of the offline design;
    the tyre forecast of the disturbance along the horizon; the online estimate of the
    actuator's dead time; the online estimate of the car's understeer gradient, which scales
    the model's wheel angle to the car's. ``road_yaw_acceleration``: the model with the road's
    yaw acceleration (:mod:`controller.law.lookahead_model`; the estimator's field of the same
    name must agree)."""

    horizon: int = 60
    single_input_stages: int = 30
    input_block_stages: int = 2
    sample_time_s: float = 0.02
    weights: LookaheadWeights = field(default_factory=LookaheadWeights)
    tube: TubeKind = TubeKind.PROBABILISTIC
    quantile: float = 0.99
    # the residual box W (half widths) per sample of z [m, m/s, rad, rad/s, rad]: the default
    # car's, made by `python -m tools.make_w` (configs/w_default_car.toml, 99 % quantile)
    w_halfwidth: tuple[float, float, float, float, float] = (0.000803, 0.01872, 0.0001041,
                                                             0.005071, 0.0)
    lateral_acceleration_max_mps2: float = 0.4 * G_MPS2
    steering_angle_max_rad: float = math.radians(25.0)
    steering_rate_max_radps: float = math.radians(15.0)
    solver: str = "daqp"
    time_limit_s: float = 0.01
    grid: SpeedGrid = field(default_factory=lambda: SpeedGrid(max_mps=TOP_SPEED_MPS))
    tyre: TyreSaturationConfig = field(default_factory=TyreSaturationConfig)
    dead_time: DeadTimeEstimateConfig = field(default_factory=DeadTimeEstimateConfig)
    understeer: UndersteerConfig = field(default_factory=UndersteerConfig)
    road_yaw_acceleration: bool = True

    def __post_init__(self) -> None:
        n = self.horizon
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_HORIZON:
            raise ValueError(f"LookaheadConfig.horizon must be an integer in [1, {MAX_HORIZON}], "
                             f"got {n!r}")
        for name in ("single_input_stages", "input_block_stages"):
            value = getattr(self, name)
            if (isinstance(value, bool) or not isinstance(value, int)
                    or not 1 <= value <= MAX_HORIZON):
                raise ValueError(f"LookaheadConfig.{name} must be an integer in "
                                 f"[1, {MAX_HORIZON}], got {value!r}")
        if self.tube not in TUBES:
            raise ValueError(f"LookaheadConfig.tube must be one of "
                             f"{', '.join(t.value for t in TUBES)}, got {self.tube!r}")
        q = self.quantile
        if not _non_negative(q) or not 0.5 <= q < 1.0:
            raise ValueError(f"LookaheadConfig.quantile must be in [0.5, 1), got {q!r}")
        if len(self.w_halfwidth) != 5 or not all(_non_negative(w) for w in self.w_halfwidth):
            raise ValueError("LookaheadConfig.w_halfwidth must be 5 finite numbers >= 0, got "
                             f"{self.w_halfwidth!r}")
        for name in ("sample_time_s", "lateral_acceleration_max_mps2", "steering_angle_max_rad",
                     "steering_rate_max_radps"):
            value = getattr(self, name)
            if not _non_negative(value) or value == 0.0:
                raise ValueError(f"LookaheadConfig.{name} must be a finite number > 0, "
                                 f"got {value!r}")
        if not _non_negative(self.time_limit_s):
            raise ValueError(f"LookaheadConfig.time_limit_s must be >= 0 s, "
                             f"got {self.time_limit_s!r}")
        if not isinstance(self.road_yaw_acceleration, bool):
            raise ValueError(f"LookaheadConfig.road_yaw_acceleration must be a bool, "
                             f"got {self.road_yaw_acceleration!r}")
        if self.solver not in ("daqp", "osqp"):
            raise ValueError(f"LookaheadConfig.solver must be 'daqp' or 'osqp', "
                             f"got {self.solver!r}")


def _non_negative(value: object) -> bool:
    return (isinstance(value, int | float) and not isinstance(value, bool)
            and math.isfinite(value) and value >= 0.0)
