"""A dense parametric QP and the solver back ends that solve it: DAQP and OSQP.

    minimise 1/2 v'H v + f'v   subject to   lower <= [I; A] v <= upper

H and A are fixed when a back end is built (one per speed point); f, lower and upper change every
cycle. The first ``n`` rows of the bounds are simple bounds on v, the rest belong to the rows of A.
A side without a bound is +-:data:`QP_INF` (1e30, which both solvers read as infinite). The
solvers' exit codes, as :class:`SolveStatus`, are here too (:data:`DAQP_STATUS`,
:data:`OSQP_STATUS`), for this QP and for the paper MPC's.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np
import osqp
import scipy.sparse as sp

from controller.law.mpc_result import SolveStatus

#: DAQP's exit flags (daqp/include/constants.h)
DAQP_STATUS = {1: SolveStatus.SOLVED, 2: SolveStatus.SOLVED, -1: SolveStatus.INFEASIBLE,
               -4: SolveStatus.MAX_ITERATIONS, -7: SolveStatus.TIME_LIMIT}
OSQP_STATUS = {
    osqp.SolverStatus.OSQP_SOLVED: SolveStatus.SOLVED,
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE: SolveStatus.SOLVED_INACCURATE,
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED: SolveStatus.MAX_ITERATIONS,
    osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED: SolveStatus.TIME_LIMIT,
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE: SolveStatus.INFEASIBLE,
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE: SolveStatus.INFEASIBLE,
    osqp.SolverStatus.OSQP_DUAL_INFEASIBLE: SolveStatus.INFEASIBLE,
    osqp.SolverStatus.OSQP_DUAL_INFEASIBLE_INACCURATE: SolveStatus.INFEASIBLE,
}
#: the statuses whose solution is used
SOLVED = (SolveStatus.SOLVED, SolveStatus.SOLVED_INACCURATE)
#: "no bound" (DAQP's and OSQP's infinity)
QP_INF = 1e30


class QpStart(NamedTuple):
    """Where an iterative solver starts: v and the duals y of the rows, in the order of the
    bounds (the simple bounds on v, then the rows of A)."""

    v: np.ndarray
    y: np.ndarray


class QpSolution(NamedTuple):
    """The solver's v (NaN where it has none), its status, iterations and solve time [s], and
    the rows' duals y where the back end gives them (for the next cycle's :class:`QpStart`)."""

    v: np.ndarray
    status: SolveStatus
    iterations: int
    solve_time_s: float
    y: np.ndarray | None = None


class QpBackend(Protocol):
    """A solver of the QP above with H and A fixed."""

    name: str
    #: whether :meth:`solve` uses a ``start`` (an active-set solver keeps its own warm start)
    takes_start: bool

    def solve(self, f: np.ndarray, lower: np.ndarray, upper: np.ndarray,
              start: QpStart | None = None) -> QpSolution: ...


class DaqpBackend:
    """DAQP (Arnstrom, Bemporad, Axehill 2022): dense dual active set, exact, warm-started
    from the last solve's active set (a ``start`` is not used)."""

    name = "daqp"
    takes_start = False

    def __init__(self, H: np.ndarray, A: np.ndarray, *, time_limit_s: float = 0.0,
                 iteration_limit: int = 1000) -> None:
        import daqp

        self._H = np.ascontiguousarray(H)
        self._A = np.ascontiguousarray(A)
        self._model = daqp.Model()
        self._settings = {"iter_limit": iteration_limit, "time_limit": time_limit_s}
        self._set_up = False

    def solve(self, f: np.ndarray, lower: np.ndarray, upper: np.ndarray,
              start: QpStart | None = None) -> QpSolution:
        if not self._set_up:
            sense = np.zeros(lower.size, dtype=np.int32)
            self._model.setup(self._H, f, self._A, upper, lower, sense)
            self._model.settings = {**self._model.settings, **self._settings}
            self._set_up = True
        else:
            self._model.update(f=f, bupper=upper, blower=lower)
        v, _, flag, info = self._model.solve()
        return QpSolution(np.array(v, dtype=float),
                          DAQP_STATUS.get(int(flag), SolveStatus.SOLVER_ERROR),
                          int(info["iterations"]), float(info["solve_time"]))


class OsqpBackend:
    """OSQP (Stellato et al. 2020): ADMM on the same condensed QP, warm-started.

    Settings: eps 1e-3 with termination checked on the scaled problem every 5 iterations
    (OSQP's default is every 25, and from a good start this QP needs about 10),
    over-relaxation 1.8, no duality-gap check and no polishing: the command is a steering angle
    quantised at 2e-5 rad, and an ADMM iterate within 1e-3 of a normalised optimum is close
    enough for it. Warm-started from ``start`` if given, else from the last solve.
    """

    name = "osqp"
    takes_start = True

    def __init__(self, H: np.ndarray, A: np.ndarray, *, eps: float = 1e-3,
                 max_iter: int = 4000, time_limit_s: float = 0.0) -> None:
        n = H.shape[0]
        self._n = n
        self._A_full = sp.csc_matrix(np.vstack([np.eye(n), A]))
        self._P = sp.csc_matrix(np.triu(H))
        self._solver = osqp.OSQP()
        self._settings = {"eps_abs": eps, "eps_rel": eps, "max_iter": max_iter, "alpha": 1.8,
                          "scaled_termination": True, "check_dualgap": False,
                          "check_termination": 5,
                          "polishing": False, "warm_starting": True, "verbose": False,
                          "time_limit": time_limit_s}
        self._set_up = False

    def solve(self, f: np.ndarray, lower: np.ndarray, upper: np.ndarray,
              start: QpStart | None = None) -> QpSolution:
        if not self._set_up:
            self._solver.setup(self._P, f, self._A_full, lower, upper, **self._settings)
            self._set_up = True
        else:
            self._solver.update(q=f, l=lower, u=upper)
        if start is not None:
            self._solver.warm_start(x=start.v, y=start.y)
        res = self._solver.solve(raise_error=False)
        if res.x is None:
            v, y = np.full(self._n, np.nan), None
        else:
            v, y = np.asarray(res.x, dtype=float), np.asarray(res.y, dtype=float)
        return QpSolution(v, OSQP_STATUS.get(res.info.status_val, SolveStatus.SOLVER_ERROR),
                          int(res.info.iter), float(res.info.solve_time), y)


def make_backend(solver: str, H: np.ndarray, A: np.ndarray, time_limit_s: float) -> QpBackend:
    """The back end named ``solver`` ("daqp" or "osqp") for H and A."""
    if solver == "daqp":
        return DaqpBackend(H, A, time_limit_s=time_limit_s)
    if solver == "osqp":
        return OsqpBackend(H, A, time_limit_s=time_limit_s)
    raise ValueError(f"solver must be 'daqp' or 'osqp', got {solver!r}")
