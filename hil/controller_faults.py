"""Faults inside the controller of a lockstep run, from the same ``[[faults]]`` tables as the
bus's (:mod:`hil.faults`): what no frame can cause, but a controller must survive.

Kinds (no ``messages``):

    solver      every QP solve within ``[at_s, at_s + duration_s)`` fails as one that ran out
                of its iteration budget (status MAX_ITERATIONS, no solution): the MPC's own
                fallback, its last plan shifted, is what the node gets (the tubesteer MPC)
    non_finite  the filter's estimate turns NaN in the cycle at ``at_s`` (a numerical fault,
                a bit flip): what every check downstream must catch

The harness calls :meth:`ControllerFaults.before_cycle` before each of the controller's
cycles; it reaches into the controller's objects as a fault would, and only for these kinds.
"""

from __future__ import annotations

import math

import numpy as np

from controller.law.lookahead_mpc import LookaheadMpc
from controller.law.mpc_result import SolveStatus
from controller.law.qp_backend import QpSolution, QpStart
from controller.node.core import ControllerCore
from hil.faults import CONTROLLER_KINDS, Fault, FaultError


class _FailingSolver:
    """A back end whose every solve fails as one with an iteration budget of 1 would."""

    name = "failing"
    takes_start = False

    def solve(self, f: np.ndarray, lower: np.ndarray, upper: np.ndarray,
              start: QpStart | None = None) -> QpSolution:
        return QpSolution(np.full(f.size, math.nan), SolveStatus.MAX_ITERATIONS, 1, 0.0)


_FAILING = _FailingSolver()


class ControllerFaults:
    """The controller kinds of a scenario's faults, applied to one controller."""

    def __init__(self, faults: tuple[Fault, ...], controller: ControllerCore) -> None:
        self.faults = tuple(f for f in faults if f.kind in CONTROLLER_KINDS)
        self._ctrl = controller
        self._done: set[int] = set()
        mpc = getattr(controller.law, "mpc", None)
        if any(f.kind == "solver" for f in self.faults) and not isinstance(mpc, LookaheadMpc):
            raise FaultError("faults: kind 'solver' acts on the tubesteer profile's MPC; this "
                             "controller runs the paper profile")
        self._mpc = mpc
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
                # as a bit flip in the filter's state would: every entry NaN
                self._ctrl.estimator._kf.x[:] = math.nan
        if self._mpc is not None:
            self._fail_solver(failing)

    def _fail_solver(self, failing: bool) -> None:
        mpc = self._mpc
        # the instance's _backend shadows the class's method while the fault lasts
        if failing and "_backend" not in vars(mpc):
            mpc._backend = lambda design: _FAILING  # type: ignore[method-assign]
        elif not failing and "_backend" in vars(mpc):
            del mpc._backend
