"""Faults inside the controller of a lockstep run, from the same ``[[faults]]`` tables as the
bus's (:mod:`hil.faults`): what no frame can cause, but a controller must survive.

Kinds (no ``messages``):

    solver      every QP solve within ``[at_s, at_s + duration_s)`` fails as one that ran out
                of its iteration budget (status MAX_ITERATIONS, no solution): the MPC's own
                fallback, its last plan shifted, is what the node gets (either profile's MPC)
    non_finite  the filter's estimate turns NaN in the cycle at ``at_s`` (a numerical fault,
                a bit flip): what every check downstream must catch

The harness calls :meth:`ControllerFaults.before_cycle` before each of the controller's
cycles; it reaches into the controller's objects as a fault would, and only for these kinds.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np

from controller.law.lookahead_mpc import LookaheadMpc
from controller.law.mpc import TubeMpc
from controller.law.mpc_result import SolveStatus
from controller.law.qp_backend import QpSolution, QpStart
from controller.law.qp_layout import QpLayout, RawSolution
from controller.node.core import ControllerCore
from hil.faults import CONTROLLER_KINDS, Fault

#: how a failed solve reports (an iteration budget of 1, used up)
_FAILED = SolveStatus.MAX_ITERATIONS


class _FailingSolver:
    """A back end of the tubesteer QP whose every solve fails."""

    name = "failing"
    takes_start = False

    def solve(self, f: np.ndarray, lower: np.ndarray, upper: np.ndarray,
              start: QpStart | None = None) -> QpSolution:
        return QpSolution(np.full(f.size, math.nan), _FAILED, 1, 0.0)


class _FailingPaperSolver:
    """A back end of the paper MPC's QP (one grid point's layout) whose every solve fails."""

    def __init__(self, layout: QpLayout) -> None:
        self.layout = layout

    def solve(self, p: np.ndarray) -> RawSolution:
        z = np.full(self.layout.nv, math.nan)
        return RawSolution(self.layout.states(z).copy(), self.layout.inputs(z).copy(), False,
                           _FAILED, 1, 0.0, functools.partial(np.copy, z))


class _FailingPoint:
    """A grid point of the paper MPC with its design and layout, and a failing back end."""

    def __init__(self, point: Any) -> None:
        self.design, self.layout = point.design, point.layout
        self.backend = _FailingPaperSolver(point.layout)


_FAILING = _FailingSolver()


class ControllerFaults:
    """The controller kinds of a scenario's faults, applied to one controller."""

    def __init__(self, faults: tuple[Fault, ...], controller: ControllerCore) -> None:
        self.faults = tuple(f for f in faults if f.kind in CONTROLLER_KINDS)
        self._ctrl = controller
        self._done: set[int] = set()
        self._mpc = getattr(controller.law, "mpc", None)
        self.touched = [0] * len(self.faults)

    def before_cycle(self, t_s: float) -> None:
        """Apply the faults active at ``t_s`` [s] (lockstep time)."""
        failing = False
        for i, fault in enumerate(self.faults):
            if fault.kind == "solver" and fault.active(t_s):
                failing = True
                self.touched[i] += 1
            elif fault.kind == "non_finite" and t_s >= fault.at_s and i not in self._done:
                self._done.add(i)
                self.touched[i] += 1
                # as a bit flip in the filter's state would: every entry NaN (in both of a late
                # pose's filters)
                estimator = self._ctrl.estimator
                for f in getattr(estimator, "filters", (estimator,)):
                    f._kf.x[:] = math.nan
        self._fail_solver(failing)

    def _fail_solver(self, failing: bool) -> None:
        """While the fault lasts, an attribute of the MPC instance shadows its class's method
        that hands out the back end: the tubesteer MPC's ``_backend``, the paper MPC's
        ``_problem`` (a grid point and its back end)."""
        mpc = self._mpc
        if isinstance(mpc, LookaheadMpc):
            name = "_backend"
        elif isinstance(mpc, TubeMpc):
            name = "_problem"
        else:
            return
        if failing == (name in vars(mpc)):
            return
        if not failing:
            delattr(mpc, name)
        elif name == "_backend":
            mpc._backend = lambda design: _FAILING  # type: ignore[method-assign]
        else:
            real = mpc._problem
            mpc._problem = lambda grid_speed: _FailingPoint(real(grid_speed))  # type: ignore[method-assign]
