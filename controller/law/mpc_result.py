"""What one cycle of the tube MPC returns: :class:`MpcResult`, its status and its activity."""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from controller.law.model import SteadyState
from controller.law.mpc_config import TubeKind
from controller.law.mpc_design import TubeMargin


class SolveStatus(enum.Enum):
    """Outcome of one cycle. Anything but SOLVED means the fallback plan was used."""

    SOLVED = "solved"
    SOLVED_INACCURATE = "solved_inaccurate"
    MAX_ITERATIONS = "max_iterations"
    TIME_LIMIT = "time_limit"
    OVER_BUDGET = "over_iteration_budget"
    INFEASIBLE = "infeasible"
    NON_FINITE_INPUT = "non_finite_input"
    NON_FINITE_SOLUTION = "non_finite_solution"
    SOLVER_ERROR = "solver_error"


@dataclass(frozen=True)
class ActiveConstraints:
    """Which constraints bind (or are violated, using slack) in the returned plan.

    rate is the step between successive nominal inputs, applied_rate the step of the command
    against the last one sent; terminal is the terminal set X_f.
    """

    lateral_error: bool
    heading_error: bool
    lateral_acceleration: bool
    input_bound: bool
    rate: bool
    applied_rate: bool
    terminal: bool

    @property
    def any(self) -> bool:
        return any(getattr(self, f.name) for f in fields(self))


@dataclass(frozen=True)
class SlackUsed:
    """The largest violation of each soft constraint, in its own unit."""

    lateral_error_m: float
    heading_error_rad: float
    lateral_acceleration_mps2: float
    applied_rate_rad: float
    terminal: float
    """The terminal set's slack, a fraction of each half-space's offset [-]."""

    @property
    def any(self) -> bool:
        return any(getattr(self, f.name) > 0.0 for f in fields(self))


_NO_SLACK = SlackUsed(0.0, 0.0, 0.0, 0.0, 0.0)
_NOTHING_ACTIVE = ActiveConstraints(False, False, False, False, False, False, False)


def _no_activity() -> tuple[ActiveConstraints, SlackUsed]:
    """The activity of a fallback: no QP solution, so nothing binds and no slack is used."""
    return _NOTHING_ACTIVE, _NO_SLACK


class WorkedOutOnce:
    """A callable that calls ``fn`` on first use and returns that value ever after (cheaper to
    make, on the latency path, than functools.cache)."""

    __slots__ = ("_fn", "_value")

    def __init__(self, fn: Callable[[], tuple[ActiveConstraints, SlackUsed]]) -> None:
        self._fn = fn
        self._value: tuple[ActiveConstraints, SlackUsed] | None = None

    def __call__(self) -> tuple[ActiveConstraints, SlackUsed]:
        if self._value is None:
            self._value = self._fn()
        return self._value


class MpcResult(NamedTuple):
    """One cycle of the MPC. Angles [rad]; states as the error state, in deviation variables.

    delta_feedback_rad is eq. 25, raw: the node passes it through controller/law/limiter.py.
    fallback says that it comes from the shifted previous plan (status says why). nominal_states
    (N+1, 4) and nominal_inputs (N,) are the nominal plan (dx_i, dd_i); the tubesteer MPC's
    plan is its inputs alone (nominal_states None: its design's Su and Zp give the states).
    solve_time_s is the solver's own solve time, wall_time_s the update + solve wall time [s];
    both 0 when no QP was solved. curvature_within_design: |kappa| <= kappa_f, where X_f is
    inside the tightened sets. detail: a reason for SOLVER_ERROR and NON_FINITE_INPUT.
    activity_of: what binds in the plan and the slack it uses, worked out when first asked
    (after the command has gone out);
    the MPCs pass a :class:`WorkedOutOnce`.
    """

    delta_feedback_rad: float
    steady_state: SteadyState
    status: SolveStatus
    fallback: bool
    iterations: int
    solve_time_s: float
    wall_time_s: float
    nominal_states: np.ndarray | None
    nominal_inputs: np.ndarray
    tube_margin: TubeMargin
    grid_speed_mps: float
    tube: TubeKind
    curvature_within_design: bool
    detail: str = ""
    activity_of: Callable[[], tuple[ActiveConstraints, SlackUsed]] = _no_activity

    @property
    def active(self) -> ActiveConstraints:
        """Which constraints bind in the returned plan (nothing for a fallback)."""
        return self.activity_of()[0]

    @property
    def slack(self) -> SlackUsed:
        """The slack the returned plan uses (none for a fallback)."""
        return self.activity_of()[1]
