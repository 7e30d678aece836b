"""A dense parametric QP and the solver back ends that solve it: DAQP and OSQP.

    minimise 1/2 v'H v + f'v   subject to   lower <= [I; A] v <= upper

H and A are fixed when a back end is built (one per speed point); f, lower and upper change every
cycle. The first ``n`` rows of the bounds are simple bounds on v, the rest belong to the rows of A.
Infinite bounds are given as +-inf.
"""

from __future__ import annotations

import enum
import time
from typing import NamedTuple, Protocol

import numpy as np
import scipy.sparse as sp

_DAQP_INF = 1e30


class QpStatus(enum.Enum):
    SOLVED = "solved"
    INFEASIBLE = "infeasible"
    NOT_CONVERGED = "not_converged"
    TIME_LIMIT = "time_limit"
    ERROR = "error"


class QpSolution(NamedTuple):
    v: np.ndarray
    status: QpStatus
    iterations: int
    solve_time_s: float


class QpBackend(Protocol):
    """A solver of the QP above with H and A fixed."""

    name: str

    def solve(self, f: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> QpSolution: ...


class DaqpBackend:
    """DAQP (Arnstrom, Bemporad, Axehill 2022): dense dual active set, exact, warm-started."""

    name = "daqp"

    def __init__(self, H: np.ndarray, A: np.ndarray, *, time_limit_s: float = 0.0,
                 iteration_limit: int = 1000) -> None:
        import daqp

        self._H = np.ascontiguousarray(H)
        self._A = np.ascontiguousarray(A)
        self._model = daqp.Model()
        self._settings = {"iter_limit": iteration_limit, "time_limit": time_limit_s}
        self._set_up = False

    def solve(self, f: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> QpSolution:
        f = np.ascontiguousarray(f, dtype=float)
        lo = np.clip(lower, -_DAQP_INF, _DAQP_INF)
        up = np.clip(upper, -_DAQP_INF, _DAQP_INF)
        if not self._set_up:
            sense = np.zeros(lo.size, dtype=np.int32)
            self._model.setup(self._H, f, self._A, up, lo, sense)
            self._model.settings = {**self._model.settings, **self._settings}
            self._set_up = True
        else:
            self._model.update(f=f, bupper=up, blower=lo)
        v, _, flag, info = self._model.solve()
        status = {1: QpStatus.SOLVED, 2: QpStatus.SOLVED, -1: QpStatus.INFEASIBLE,
                  -2: QpStatus.NOT_CONVERGED, -4: QpStatus.TIME_LIMIT}.get(int(flag),
                                                                          QpStatus.ERROR)
        return QpSolution(np.array(v, dtype=float), status, int(info["iterations"]),
                          float(info["solve_time"]))


class OsqpBackend:
    """OSQP (Stellato et al. 2020): ADMM on the same condensed QP, warm-started.

    Settings: eps 1e-3 with termination checked on the scaled problem, over-relaxation 1.8, no
    duality-gap check and no polishing: the command is a steering angle quantised at 1e-4 rad,
    and an ADMM iterate within 1e-3 of a normalised optimum is closer than that.
    """

    name = "osqp"

    def __init__(self, H: np.ndarray, A: np.ndarray, *, eps: float = 1e-3,
                 max_iter: int = 4000, time_limit_s: float = 0.0) -> None:
        import osqp

        n = H.shape[0]
        self._A_full = sp.csc_matrix(np.vstack([np.eye(n), A]))
        self._P = sp.csc_matrix(np.triu(H))
        self._solver = osqp.OSQP()
        self._kwargs = {"eps_abs": eps, "eps_rel": eps, "max_iter": max_iter, "alpha": 1.8,
                        "scaled_termination": True, "check_dualgap": False,
                        "polishing": False, "warm_starting": True, "verbose": False,
                        "time_limit": time_limit_s}
        self._set_up = False

    def solve(self, f: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> QpSolution:
        import osqp

        if not self._set_up:
            kwargs = dict(self._kwargs)
            try:
                self._solver.setup(self._P, f, self._A_full, lower, upper, **kwargs)
            except (TypeError, ValueError):
                kwargs.pop("check_dualgap", None)
                self._solver.setup(self._P, f, self._A_full, lower, upper, **kwargs)
            self._set_up = True
        else:
            self._solver.update(q=f, l=lower, u=upper)
        t0 = time.perf_counter()
        res = self._solver.solve()
        elapsed = time.perf_counter() - t0
        val = res.info.status_val
        if val in (osqp.constant("OSQP_SOLVED"), osqp.constant("OSQP_SOLVED_INACCURATE")):
            status = QpStatus.SOLVED
        elif val in (osqp.constant("OSQP_PRIMAL_INFEASIBLE"),
                     osqp.constant("OSQP_PRIMAL_INFEASIBLE_INACCURATE")):
            status = QpStatus.INFEASIBLE
        elif val == osqp.constant("OSQP_MAX_ITER_REACHED"):
            status = QpStatus.NOT_CONVERGED
        elif val == osqp.constant("OSQP_TIME_LIMIT_REACHED"):
            status = QpStatus.TIME_LIMIT
        else:
            status = QpStatus.ERROR
        v = np.array(res.x, dtype=float) if res.x is not None else np.full(_rows(self._P), np.nan)
        return QpSolution(v, status, int(res.info.iter), elapsed)


def _rows(P: sp.csc_matrix) -> int:
    return int(P.shape[0])


def make_backend(solver: str, H: np.ndarray, A: np.ndarray, time_limit_s: float) -> QpBackend:
    if solver == "daqp":
        return DaqpBackend(H, A, time_limit_s=time_limit_s)
    if solver == "osqp":
        return OsqpBackend(H, A, time_limit_s=time_limit_s)
    raise ValueError(f"solver must be 'daqp' or 'osqp', got {solver!r}")
