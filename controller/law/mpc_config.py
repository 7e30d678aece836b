"""The configuration of the paper profile's tube MPC (controller.law.mpc): :class:`MpcConfig`.

The constraint set X and U, the cost weights, OSQP's settings and the speed grid, each a frozen
dataclass checked at construction. The decisions behind them are in :mod:`controller.law.mpc`.
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass, field, fields

import numpy as np

from controller.law.model import G_MPS2

#: The controller profiles: ``tubesteer`` (the actuator- and road-aware MPC of
#: controller.law.lookahead_mpc, the default of every command line) and ``paper`` (this module's
#: MPC, SAE 2019-01-0693 as published).
PROFILES = ("tubesteer", "paper")


class TubeKind(enum.Enum):
    """Which set the constraints are tightened by (see the module docstring)."""

    PAPER = "paper"
    RIGOROUS = "rigorous"
    NONE = "none"
    PROBABILISTIC = "probabilistic"
    """Chance-constraint tightening: the tubesteer profile's (controller.law.lookahead_mpc)."""


#: The tubes of each profile's MPC, its robust controller's default first; NONE is the
#: conventional MPC of the same QP.
PROFILE_TUBES = {
    "tubesteer": (TubeKind.PROBABILISTIC, TubeKind.RIGOROUS, TubeKind.NONE),
    "paper": (TubeKind.PAPER, TubeKind.RIGOROUS, TubeKind.NONE),
}


def _positive(owner: str, name: str, value: object, allow_zero: bool = False) -> None:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0.0 or (value == 0.0 and not allow_zero):
        kind = "non-negative" if allow_zero else "positive"
        raise ValueError(f"{owner}.{name} must be a finite {kind} number, got {value!r}")


def _check_all_positive(obj: object, allow_zero: tuple[str, ...] = ()) -> None:
    for f in fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, tuple):
            for i, v in enumerate(value):
                _positive(type(obj).__name__, f"{f.name}[{i}]", v, allow_zero=True)
        else:
            _positive(type(obj).__name__, f.name, value, allow_zero=f.name in allow_zero)


@dataclass(frozen=True)
class ConstraintBounds:
    """The constraint set X and U (EQUATIONS.md section 4) and the steering rate limit.

    lateral_error_max_m: half of a 3.75 m lane less half of a 1.75 m wide car. heading_error_
    max_rad: the small-angle limit of the error model (sin differs from the angle by 1 %).
    lateral_acceleration_max_mps2: 0.4 g, the validity of the linear tyre model the paper
    assumes. steering_angle_max_rad, steering_rate_max_radps: paper eq. 37, road-wheel angle.
    """

    lateral_error_max_m: float = 1.0
    heading_error_max_rad: float = 0.25
    lateral_acceleration_max_mps2: float = 0.4 * G_MPS2
    steering_angle_max_rad: float = math.radians(25.0)
    steering_rate_max_radps: float = math.radians(15.0)

    def __post_init__(self) -> None:
        _check_all_positive(self)


@dataclass(frozen=True)
class CostWeights:
    """Stage cost dx'Q dx + R dd^2 + rho (C dx + D dd)^2 and the slack penalty.

    state_weights: diagonal of Q in [1/m^2, s^2/m^2, 1/rad^2, s^2/rad^2]; input_weight: R in
    [1/rad^2]; lateral_acceleration_weight: rho in [s^4/m^2]. Slacks are fractions of their
    constraint's bound; slack_linear_weight is the exact (l1) penalty, which must exceed the
    constraints' multipliers for the softening to be exact, slack_quadratic_weight the quadratic
    one that keeps the QP strictly convex in the slacks. generator_weight [-] is a small cost
    on the squared tube generator coefficients xi: many xi give the same dx_0 (Z_N has 16
    generators in 4 dimensions), and without a tie-break the QP is degenerate and OSQP needs
    hundreds of iterations; the constraint dx_0 in dx (+) (-Z) is still imposed exactly.

    Defaults: Q = diag(10, 0, 1, 0), R = 1, rho = 0.1 give K with an e_y time constant of about
    0.45 s at 22 m/s, and leave half the a_y bound to the nominal plan with the Table 1 W (the
    Z_4 tube takes 1.95 of 3.92 m/s^2; rho = 0.03 would leave a quarter, rho = 0 nothing). The
    l1 weight 1e3 is about 250 times the largest multiplier of a soft row measured on random
    states (about 4 in these normalised units). The generator weight 1e-2 moved delta_feedback
    by at most 3e-4 rad against 0 in the same measurement.
    """

    state_weights: tuple[float, float, float, float] = (10.0, 0.0, 1.0, 0.0)
    input_weight: float = 1.0
    lateral_acceleration_weight: float = 0.1
    slack_linear_weight: float = 1.0e3
    slack_quadratic_weight: float = 1.0e2
    generator_weight: float = 1.0e-2

    def __post_init__(self) -> None:
        if len(self.state_weights) != 4:
            raise ValueError("CostWeights.state_weights must have 4 entries, got "
                             f"{len(self.state_weights)}")
        _check_all_positive(self, allow_zero=("lateral_acceleration_weight", "generator_weight"))


@dataclass(frozen=True)
class OsqpSettings:
    """OSQP settings used for every grid point (names as in OSQP 1.x).

    eps 1e-3 with polishing: the polished solution is exact once ADMM has found the active set,
    which it does in most cycles (the bench measures the error against a tight interior-point
    solution); max_iter 4000 is a few milliseconds here, well inside the 20 ms cycle.
    """

    eps_abs: float = 1e-3
    eps_rel: float = 1e-3
    max_iter: int = 4000
    check_termination: int = 5
    polishing: bool = True
    rho: float = 0.1
    adaptive_rho: bool = True

    def __post_init__(self) -> None:
        for name in ("eps_abs", "eps_rel", "rho"):
            _positive("OsqpSettings", name, getattr(self, name))
        for name in ("max_iter", "check_termination"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"OsqpSettings.{name} must be an integer >= 1, got {v!r}")

    def as_kwargs(self) -> dict[str, object]:
        return {"eps_abs": self.eps_abs, "eps_rel": self.eps_rel, "max_iter": self.max_iter,
                "check_termination": self.check_termination, "polishing": int(self.polishing),
                "rho": self.rho, "adaptive_rho": int(self.adaptive_rho), "warm_starting": 1,
                "verbose": 0}


#: the most terms of the mRPI outer approximation a config may ask for (the default 2000 is
#: reached only by a tube that does not converge)
MAX_RPI_TERMS = 10000
#: the most speed points a grid may have: 0.1 m/s steps over 0-100 m/s
MAX_GRID_POINTS = 1001


@dataclass(frozen=True)
class SpeedGrid:
    """Grid speeds min_mps, min_mps + step_mps, ..., max_mps [m/s] (the last one included), at
    most :data:`MAX_GRID_POINTS` of them (each is an offline design the node builds before its
    loop: a grid too fine would keep it from ever starting)."""

    min_mps: float = 3.0
    max_mps: float = 40.0
    step_mps: float = 0.5

    def __post_init__(self) -> None:
        _check_all_positive(self)
        if self.max_mps < self.min_mps:
            raise ValueError(f"SpeedGrid.max_mps {self.max_mps} is below min_mps {self.min_mps}")
        points = (self.max_mps - self.min_mps) / self.step_mps + 1
        if points > MAX_GRID_POINTS:
            raise ValueError(f"SpeedGrid: {self.min_mps:g}..{self.max_mps:g} m/s in steps of "
                             f"{self.step_mps:g} m/s is {math.floor(points)} points, more than "
                             f"{MAX_GRID_POINTS}")

    @functools.cached_property  # asked on every cycle (nearest), of frozen fields
    def size(self) -> int:
        return math.floor((self.max_mps - self.min_mps) / self.step_mps + 1e-9) + 1

    def speeds(self) -> np.ndarray:
        return self.min_mps + self.step_mps * np.arange(self.size)

    def nearest(self, speed_mps: float) -> float:
        """The grid speed nearest to ``speed_mps`` (the end points beyond the grid)."""
        i = min(max(round((speed_mps - self.min_mps) / self.step_mps), 0), self.size - 1)
        return self.min_mps + self.step_mps * i


@dataclass(frozen=True)
class MpcConfig:
    """Everything the MPC needs besides the car and W.

    horizon: N (paper Table 1: 4). sample_time_s: T [s]. discretisation: "zoh" or "euler".
    rpi_epsilon: relative accuracy of the mRPI outer approximation (F inside (1 + eps) F_inf);
    rpi_max_terms: most terms s tried. terminal_curvature_fraction: the share of the tightened
    a_y and steering bounds reserved for the steady state when computing X_f. iteration_budget:
    solver iterations above which a solved QP is still treated as a failure (<= osqp.max_iter).
    daqp_time_limit_s: DAQP's time limit per solve [s], the real-time bound of an active-set
    method, whose iteration count has no useful bound: a QP not solved within it falls back
    (status TIME_LIMIT). It never exceeds half of sample_time_s; 0 removes it (offline use
    only). 10 ms is half the 20 ms period, so the command still leaves before the next
    deadline (the rest of a cycle takes about 1 ms). Measured: tools.qp_bench gives p99
    0.1-0.4 ms for the paper and conventional QPs at N <= 8; the rigorous QP (260 generator
    coefficients) takes up to 17 ms from a cold start, and in the 80 km/h light-car run 1 of
    520 cycles reached the limit (max 8.6 ms otherwise).
    active_tolerance: a constraint counts as active within this fraction of its bound [-].
    solver: "daqp" (default; the dense dual active-set method of Arnstrom et al. on the condensed
    QP) or "osqp" (ADMM on the sparse QP). Why DAQP is the default: measured by tools.qp_bench
    on this QP, it is exact (the active set is solved, not approached) and 20 to 50 times faster
    (p50 26 us against 1.2 ms at N = 4), which the 20 ms loop's latency budget needs; OSQP needs
    hundreds of ADMM iterations here whatever its settings (rho, scaling, adaptive rho interval,
    a condensed form: each tried), and on the rigorous QP, with hundreds of generator
    coefficients, it often does not converge at all. OSQP stays a full backend of the same QP,
    tested against the same reference. rpi_epsilon 0.2 keeps the rigorous tube within 20 % of
    the minimal RPI set with about half the generators that 0.05 needs.
    """

    horizon: int = 4
    sample_time_s: float = 0.02
    discretisation: str = "zoh"
    tube: TubeKind = TubeKind.PAPER
    bounds: ConstraintBounds = field(default_factory=ConstraintBounds)
    weights: CostWeights = field(default_factory=CostWeights)
    osqp: OsqpSettings = field(default_factory=OsqpSettings)
    grid: SpeedGrid = field(default_factory=SpeedGrid)
    rpi_epsilon: float = 0.2
    rpi_max_terms: int = 2000
    terminal_curvature_fraction: float = 0.5
    iteration_budget: int = 4000
    daqp_time_limit_s: float = 0.01
    active_tolerance: float = 1e-3
    solver: str = "daqp"
    profile: str = "paper"

    def __post_init__(self) -> None:
        if not isinstance(self.horizon, int) or isinstance(self.horizon, bool) or self.horizon < 1:
            raise ValueError(f"MpcConfig.horizon must be an integer >= 1, got {self.horizon!r}")
        _positive("MpcConfig", "sample_time_s", self.sample_time_s)
        if self.discretisation not in ("zoh", "euler"):
            raise ValueError("MpcConfig.discretisation must be 'zoh' or 'euler', got "
                             f"{self.discretisation!r}")
        if not isinstance(self.tube, TubeKind):
            object.__setattr__(self, "tube", _tube_kind(self.tube))
        if self.tube not in PROFILE_TUBES["paper"]:
            raise ValueError(f"MpcConfig.tube {self.tube.value!r} is not the paper MPC's (it has "
                             f"{', '.join(t.value for t in PROFILE_TUBES['paper'])}; "
                             "'probabilistic' is [lookahead] tube)")
        if self.profile not in PROFILES:
            raise ValueError(f"MpcConfig.profile must be one of {', '.join(PROFILES)}, "
                             f"got {self.profile!r}")
        _positive("MpcConfig", "rpi_epsilon", self.rpi_epsilon)
        _positive("MpcConfig", "active_tolerance", self.active_tolerance)
        f = self.terminal_curvature_fraction
        if not isinstance(f, int | float) or not 0.0 <= f < 1.0:
            raise ValueError(f"MpcConfig.terminal_curvature_fraction must be in [0, 1), got {f!r}")
        t = self.daqp_time_limit_s
        if not isinstance(t, int | float) or isinstance(t, bool) or not 0.0 <= t < math.inf:
            raise ValueError(f"MpcConfig.daqp_time_limit_s must be >= 0 s (0: none), got {t!r}")
        for name in ("rpi_max_terms", "iteration_budget"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"MpcConfig.{name} must be an integer >= 1, got {v!r}")
        if self.rpi_max_terms > MAX_RPI_TERMS:
            raise ValueError(f"MpcConfig.rpi_max_terms must be at most {MAX_RPI_TERMS} (each "
                             f"term is a set operation before the loop), got "
                             f"{self.rpi_max_terms!r}")
        if self.iteration_budget > self.osqp.max_iter:
            raise ValueError(f"MpcConfig.iteration_budget {self.iteration_budget} exceeds "
                             f"osqp.max_iter {self.osqp.max_iter}")
        if self.solver not in ("osqp", "daqp"):
            raise ValueError(f"MpcConfig.solver must be 'osqp' or 'daqp', got {self.solver!r}")


def _tube_kind(value: object) -> TubeKind:
    try:
        return TubeKind(value)
    except ValueError:
        names = ", ".join(k.value for k in TubeKind)
        raise ValueError(f"MpcConfig.tube must be one of {names}, got {value!r}") from None
