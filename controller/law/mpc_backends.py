"""The solver back ends of the tube MPC's QP (:class:`controller.law.qp_layout.QpLayout`).

Both satisfy :class:`MpcBackend`: set up once per grid point, then :meth:`MpcBackend.solve` per
cycle at the cycle's parameters. :class:`DaqpBackend` (the default) solves the condensed QP with
DAQP's dense dual active set; :class:`OsqpBackend` the sparse QP with OSQP's ADMM.
"""

from __future__ import annotations

import functools
import math
from typing import Protocol

import numpy as np
import osqp

from controller.law.mpc_config import MpcConfig, OsqpSettings, TubeKind
from controller.law.mpc_result import SolveStatus
from controller.law.qp_backend import DAQP_STATUS, OSQP_STATUS
from controller.law.qp_layout import QpLayout, RawSolution


class MpcBackend(Protocol):
    """A solver of one :class:`QpLayout`: set up once, then one solve per cycle."""

    layout: QpLayout

    def solve(self, p: np.ndarray) -> RawSolution:
        """The QP at the parameters p of :meth:`QpLayout.parameters`."""
        ...




class OsqpBackend:
    """One OSQP workspace for one layout: set up once, then update(l, u) + solve()."""

    def __init__(self, layout: QpLayout, settings: OsqpSettings) -> None:
        self.layout = layout
        self.solver = osqp.OSQP()
        self.solver.setup(layout.P, layout.q, layout.A, layout.l, layout.u,
                          **settings.as_kwargs())

    def solve(self, p: np.ndarray) -> RawSolution:
        lay = self.layout
        lower, upper = lay.bounds(p)
        self.solver.update(l=lower, u=upper)
        res = self.solver.solve(raise_error=False)
        status = OSQP_STATUS.get(res.info.status_val, SolveStatus.SOLVER_ERROR)
        z = np.full(lay.nv, math.nan) if res.x is None else np.asarray(res.x, dtype=float)
        return RawSolution(lay.states(z).copy(), lay.inputs(z).copy(),
                           bool(np.all(np.isfinite(z))), status, int(res.info.iter),
                           float(res.info.solve_time), functools.partial(np.copy, z))


_DAQP_INF = 1e30


class DaqpBackend:
    """The same QP on DAQP (dense dual active set), condensed once at set-up.

    The equality rows (dynamics and initial state) give z = M v + m(dx_meas), v the inputs,
    generator coefficients and slacks; the Hessian M'PM is dense and positive definite (R > 0,
    generator_weight > 0, slack_quadratic_weight > 0). Per cycle only the linear cost and the
    bounds change; rows that touch one variable of v become DAQP's simple bounds. The layout's
    bounds are affine in the cycle's parameters p, and so, through the condensing, are DAQP's
    bounds, its linear cost and the eliminated states: one matrix product per cycle
    (``self.T @ p + self.c``) gives them all.
    """

    def __init__(self, layout: QpLayout, config: MpcConfig) -> None:
        try:
            import daqp
        except ImportError as exc:  # a dependency, but an install can still lack it
            raise ValueError("MpcConfig.solver = 'daqp' needs the daqp package "
                             "(pip install daqp), or choose solver = 'osqp'") from exc
        if config.tube is not TubeKind.NONE and config.weights.generator_weight <= 0.0:
            raise ValueError("MpcConfig.solver = 'daqp' needs CostWeights.generator_weight > 0 "
                             "(a positive definite condensed Hessian)")
        A = layout.A.toarray()
        P = layout.P_dense
        nx = layout.ix_u
        nvar = layout.nv - nx
        eq = np.concatenate([np.arange(layout.n_dynamics), layout.rows_init])
        ineq = np.setdiff1d(np.arange(A.shape[0]), eq)
        Ex_inv = np.linalg.inv(A[eq][:, :nx])
        self.M = np.vstack([-Ex_inv @ A[eq][:, nx:], np.eye(nvar)])
        self.M_x = np.ascontiguousarray(self.M[:nx])
        self.nx, self.N = nx, layout.N
        H = self.M.T @ P @ self.M
        self.H = (H + H.T) / 2.0
        Ac = A[ineq] @ self.M
        single = [(i, int(np.flatnonzero(np.abs(Ac[i]) > 1e-14)[0])) for i in range(Ac.shape[0])
                  if np.count_nonzero(np.abs(Ac[i]) > 1e-14) == 1]
        bound_row: dict[int, int] = {}
        for i, j in single:
            bound_row.setdefault(j, i)
        bound_src = np.array([bound_row.get(j, -1) for j in range(nvar)])
        if np.any(bound_src < 0):
            raise ValueError("every condensed variable needs a bound row")
        div = np.array([Ac[r, j] for j, r in enumerate(bound_src)])
        general = np.setdiff1d(np.arange(Ac.shape[0]), bound_src)
        self.A_general = np.ascontiguousarray(Ac[general])
        # the eliminated states x_free = x_of_e l[eq] (l[eq] = u[eq]: 0 and dx_meas) are affine
        # in p, and so are the inequality rows once the states' share is moved to the bounds
        if np.any(layout.l_fixed[eq] != 0.0):
            raise ValueError("the equality rows must be parametric only")
        X = Ex_inv @ layout.l_of_p[eq]
        shift = A[ineq][:, :nx] @ X
        lo_T, lo_c = layout.l_of_p[ineq] - shift, layout.l_fixed[ineq]
        hi_T, hi_c = layout.u_of_p[ineq] - shift, layout.u_fixed[ineq]
        pos = (div > 0.0)[:, None]
        src = bound_src
        # a simple bound divides its row by the variable's coefficient (a negative one swaps)
        with np.errstate(invalid="ignore"):
            low_T = np.vstack([np.where(pos, lo_T[src], hi_T[src]) / div[:, None],
                               lo_T[general]])
            low_c = np.concatenate([np.where(pos[:, 0], lo_c[src], hi_c[src]) / div,
                                    lo_c[general]])
            up_T = np.vstack([np.where(pos, hi_T[src], lo_T[src]) / div[:, None],
                              hi_T[general]])
            up_c = np.concatenate([np.where(pos[:, 0], hi_c[src], lo_c[src]) / div,
                                   hi_c[general]])
        f_of_x = self.M.T @ P[:, :nx]
        self.n_rows = low_c.size
        self.n_var = nvar
        self.T = np.ascontiguousarray(np.vstack([low_T, up_T, f_of_x @ X, X]))
        self.c = np.concatenate([low_c, up_c, self.M.T @ layout.q, np.zeros(nx)])
        if not np.all(np.isfinite(self.T)) or np.any(np.isnan(self.c)):
            raise ValueError("DAQP condensing: the per-cycle map of the QP is not finite")
        self.model = daqp.Model()
        # the time limit is the real-time bound; the iteration cap only stops a cycling solver
        limit = config.daqp_time_limit_s
        if limit > 0.0:
            limit = min(limit, 0.5 * config.sample_time_s)
        self.settings = {"iter_limit": config.osqp.max_iter, "time_limit": limit}
        self._set_up = False
        self.layout = layout

    def qp_data(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(lower, upper, f, x_free) of the condensed QP at parameters p; infinite bounds are
        DAQP's +-1e30. A fresh array each call: DAQP keeps a view of what it was given."""
        out = self.T @ p
        out += self.c
        k = self.n_rows
        bounds = out[:2 * k]
        # (np.clip with scalar limits costs several times these two)
        np.minimum(bounds, _DAQP_INF, out=bounds)
        np.maximum(bounds, -_DAQP_INF, out=bounds)
        return out[:k], out[k:2 * k], out[2 * k:2 * k + self.n_var], out[2 * k + self.n_var:]

    def solve(self, p: np.ndarray) -> RawSolution:
        lower, upper, f, x_free = self.qp_data(p)
        if not self._set_up:
            sense = np.zeros(lower.size, dtype=np.int32)
            self.model.setup(self.H, f, self.A_general, upper, lower, sense)
            self.model.settings = {**self.model.settings, **self.settings}
            self._set_up = True
        else:
            self.model.update(f=f, bupper=upper, blower=lower)
        v, _, flag, info = self.model.solve()
        status = DAQP_STATUS.get(int(flag), SolveStatus.SOLVER_ERROR)
        states = self.M_x @ v
        states += x_free
        # (np.add.reduce: the reduction v.sum() runs, without its Python-level wrapper)
        return RawSolution(states.reshape(self.N + 1, 4), v[:self.N],
                           math.isfinite(np.add.reduce(v)),
                           status, int(info["iterations"]), float(info["solve_time"]),
                           functools.partial(self._primal, v, x_free))

    def _primal(self, v: np.ndarray, x_free: np.ndarray) -> np.ndarray:
        z = self.M @ v
        z[:self.nx] += x_free
        return z
