"""The QP of eq. 23 at one grid point as matrices (:class:`QpLayout`), and a backend's answer."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from controller.law.mpc_config import MpcConfig, TubeKind
from controller.law.mpc_design import SpeedPointDesign
from controller.law.mpc_result import SolveStatus

#: entries of the per-cycle parameter vector of :meth:`QpLayout.parameters`
PARAMETERS = 9


class QpLayout:
    """The QP of eq. 23 at one grid point as matrices: min 1/2 z'Pz + q'z, l <= A z <= u.

    Variable vector z = [dx_0..dx_N, dd_0..dd_{N-1}, xi (tube generators), stage slacks (e_y,
    e_psi, a_y per stage), terminal slack, applied-rate slack]. P, q and A are fixed; l and u
    are affine in the cycle's parameters (the measurement, the curvature and the last command,
    :meth:`parameters`), and :meth:`bounds` gives them; ``l`` and ``u`` are the set-up values.
    Every inequality row except the dynamics and the initial condition is divided by its bound,
    so that the slacks (and the activity tolerance) are fractions of it. Any solver of
    l <= A z <= u can use it (DAQP condensed, OSQP as it is).
    """

    def __init__(self, design: SpeedPointDesign, config: MpcConfig) -> None:
        self.design = design
        N = config.horizon
        n = 4
        G = design.tube_set.generators if design.tube is not TubeKind.NONE else np.zeros((n, 0))
        m = G.shape[1]
        self.N, self.m = N, m
        self.ix_x = 0
        self.ix_u = n * (N + 1)
        self.ix_xi = self.ix_u + N
        self.ix_s = self.ix_xi + m
        self.ix_st = self.ix_s + 3 * N
        self.ix_sr = self.ix_st + 1
        nv = self.ix_sr + 1
        self.nv = nv
        b = config.bounds
        self.scale_ey = b.lateral_error_max_m
        self.scale_epsi = b.heading_error_max_rad
        self.scale_ay = b.lateral_acceleration_max_mps2
        self.scale_u = b.steering_angle_max_rad
        self.scale_rate = design.rate_step_rad
        Ad, Bd = design.discrete.Ad, design.discrete.Bd[:, 0]
        K = design.K[0]
        C, D = design.C, design.D
        entries: list[tuple[int, int, float]] = []
        lo: list[float] = []
        hi: list[float] = []

        def xcol(i: int) -> int:
            return self.ix_x + n * i

        def add(row: list[tuple[int, float]], low: float, high: float) -> int:
            r = len(lo)
            entries.extend((r, col, val) for col, val in row if val != 0.0)
            lo.append(low)
            hi.append(high)
            return r

        def group(first: int) -> np.ndarray:
            return np.arange(first, len(lo))

        # dynamics dx_{i+1} - Ad dx_i - Bd dd_i = 0
        for i in range(N):
            for k in range(n):
                row = [(xcol(i + 1) + k, 1.0), *((xcol(i) + j, -Ad[k, j]) for j in range(n))]
                add([*row, (self.ix_u + i, -Bd[k])], 0.0, 0.0)
        self.n_dynamics = len(lo)
        # initial: dx_0 + G xi = dx_meas (every tube set here is centred at the origin)
        first = len(lo)
        for k in range(n):
            add([(xcol(0) + k, 1.0), *((self.ix_xi + j, G[k, j]) for j in range(m))], 0.0, 0.0)
        self.rows_init = group(first)
        first = len(lo)
        for j in range(m):
            add([(self.ix_xi + j, 1.0)], -1.0, 1.0)
        self.rows_xi = group(first)
        # soft stage constraints, two rows each: row/scale + s >= low, row/scale - s <= high
        ebar = design.lateral_error_bar_m / self.scale_ey
        pbar = design.heading_error_bar_rad / self.scale_epsi
        self.rows_ey: list[int] = []
        self.rows_epsi: list[int] = []
        self.rows_ay_lo: list[int] = []
        self.rows_ay_hi: list[int] = []
        for i in range(N):
            s_ey, s_ep, s_ay = (self.ix_s + 3 * i + k for k in range(3))
            ey = [(xcol(i), 1.0 / self.scale_ey)]
            self.rows_ey += [add([*ey, (s_ey, 1.0)], -ebar, np.inf),
                             add([*ey, (s_ey, -1.0)], -np.inf, ebar)]
            ep = [(xcol(i) + 2, 1.0 / self.scale_epsi)]
            self.rows_epsi += [add([*ep, (s_ep, 1.0)], -pbar, np.inf),
                               add([*ep, (s_ep, -1.0)], -np.inf, pbar)]
            ay = [(xcol(i) + j, C[j] / self.scale_ay) for j in range(n)]
            ay.append((self.ix_u + i, D / self.scale_ay))
            self.rows_ay_lo.append(add([*ay, (s_ay, 1.0)], -np.inf, np.inf))
            self.rows_ay_hi.append(add([*ay, (s_ay, -1.0)], -np.inf, np.inf))
        # hard input bounds, shifted by delta_ss per cycle
        first = len(lo)
        for i in range(N):
            add([(self.ix_u + i, 1.0 / self.scale_u)], -np.inf, np.inf)
        self.rows_u = group(first)
        # hard rate between successive nominal inputs
        first = len(lo)
        rbar = design.rate_bar_rad / self.scale_rate
        for i in range(N - 1):
            step = 1.0 / self.scale_rate
            add([(self.ix_u + i + 1, step), (self.ix_u + i, -step)], -rbar, rbar)
        self.rows_rate = group(first)
        # soft terminal set (rows divided by their offsets) and |K dx_N - dd_{N-1}| <= rate step
        Hf, bf = design.terminal_set.H, design.terminal_set.b
        first = len(lo)
        for k in range(Hf.shape[0]):
            add([*((xcol(N) + j, Hf[k, j] / bf[k]) for j in range(n)), (self.ix_st, -1.0)],
                -np.inf, 1.0)
        if design.tube is TubeKind.RIGOROUS:
            # the shifted plan appends K dx_N after dd_{N-1}: keep that step within the rate too
            couple = [*((xcol(N) + j, K[j] / self.scale_rate) for j in range(n)),
                      (self.ix_u + N - 1, -1.0 / self.scale_rate)]
            add([*couple, (self.ix_st, 1.0)], -rbar, np.inf)
            add([*couple, (self.ix_st, -1.0)], -np.inf, rbar)
        self.rows_terminal = group(first)
        # soft applied rate: (dd_0 - K dx_0)/rate within (last - delta_ss - K dx_meas)/rate +- 1
        applied = [(xcol(0) + j, -K[j] / self.scale_rate) for j in range(n)]
        applied.append((self.ix_u, 1.0 / self.scale_rate))
        self.rows_applied = np.array([add([*applied, (self.ix_sr, 1.0)], -np.inf, np.inf),
                                      add([*applied, (self.ix_sr, -1.0)], -np.inf, np.inf)])
        first = len(lo)
        for j in range(self.ix_s, nv):
            add([(j, 1.0)], 0.0, np.inf)
        self.rows_slack = group(first)
        r, c, v = zip(*entries, strict=True)
        self.A = sp.csc_matrix((v, (r, c)), shape=(len(lo), nv))
        self.l = np.array(lo)
        self.u = np.array(hi)
        self.A_dense = self.A.toarray()
        groups = [self.rows_ey, self.rows_epsi, self.rows_ay_lo + self.rows_ay_hi, self.rows_u,
                  self.rows_rate if N > 1 else self.rows_u, self.rows_applied, self.rows_terminal]
        self.group_order = np.concatenate([np.asarray(g, dtype=int) for g in groups])
        self.group_starts = np.cumsum([0] + [len(g) for g in groups[:-1]])
        self.rows_ay_lo_arr = np.array(self.rows_ay_lo)
        self.rows_ay_hi_arr = np.array(self.rows_ay_hi)
        # cost sum dx'Q dx + 2 dx'S dd + R dd^2 + dx_N'P dx_N + l1 s + l2 s^2
        Pm = np.zeros((nv, nv))
        for i in range(N):
            a, ui = xcol(i), self.ix_u + i
            Pm[a:a + n, a:a + n] = 2.0 * design.Q
            Pm[a:a + n, ui] = Pm[ui, a:a + n] = 2.0 * design.S
            Pm[ui, ui] = 2.0 * design.R
        a = xcol(N)
        Pm[a:a + n, a:a + n] = 2.0 * design.P
        w = config.weights
        idx = np.arange(self.ix_xi, self.ix_s)
        Pm[idx, idx] = 2.0 * w.generator_weight
        idx = np.arange(self.ix_s, nv)
        Pm[idx, idx] = 2.0 * w.slack_quadratic_weight
        self.P_dense = Pm
        self.P = sp.triu(sp.csc_matrix(Pm), format="csc")
        self.q = np.zeros(nv)
        self.q[self.ix_s:] = w.slack_linear_weight
        self.K_floats = tuple(K.tolist())
        self._parametric_bounds(K)

    def parameters(self, dx_meas: np.ndarray, steering_ss_rad: float, road_lat_acc_mps2: float,
                   last_command_rad: float, feedforward_rad: float = 0.0,
                   feedback_weight: float = 1.0) -> np.ndarray:
        """The per-cycle parameter vector p of :meth:`bounds` (``PARAMETERS`` entries).

        dx_meas: measured deviation state; steering_ss_rad: delta_ss [rad];
        road_lat_acc_mps2: Vx^2 kappa [m/s^2]; the applied command is feedback_weight *
        delta_feedback + feedforward_rad [rad] and its step from last_command_rad [rad] is the
        rate-limited one: |delta_fb - (last - ff) / weight| <= rate step / weight.
        """
        x0, x1, x2, x3 = dx_meas
        return np.array([x0, x1, x2, x3, steering_ss_rad, road_lat_acc_mps2,
                         (last_command_rad - feedforward_rad) / feedback_weight,
                         1.0 / feedback_weight, 1.0])

    def bounds(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(l, u) at the parameters p of :meth:`parameters`: affine in p, fixed rows kept."""
        return self.l_fixed + self.l_of_p @ p, self.u_fixed + self.u_of_p @ p

    def _parametric_bounds(self, K: np.ndarray) -> None:
        """l = l_fixed + l_of_p p and u = u_fixed + u_of_p p: the rows that change per cycle.

        p = [dx_meas (4), delta_ss, Vx^2 kappa, target, 1/w, 1], target = (last - ff) / w:
        the initial condition dx_0 + G xi = dx_meas; the lateral acceleration bound shifted by
        the road's (-abar - Vx^2 kappa <= a_y <= abar - Vx^2 kappa); the input bound shifted by
        delta_ss; the applied rate (dd_0 - K dx_0) / r within (target - delta_ss - K dx_meas) /
        r -+ 1/w. Being affine, it composes with any fixed linear map of a backend (DAQP's
        condensing) into one matrix product per cycle.
        """
        d = self.design
        rows = self.l.size
        L = np.zeros((rows, PARAMETERS))
        U = np.zeros((rows, PARAMETERS))
        for k, r in enumerate(self.rows_init):
            L[r, k] = U[r, k] = 1.0
        abar = d.lateral_acceleration_bar_mps2 / self.scale_ay
        L[self.rows_ay_lo_arr, 5] = U[self.rows_ay_hi_arr, 5] = -1.0 / self.scale_ay
        L[self.rows_ay_lo_arr, 8], U[self.rows_ay_hi_arr, 8] = -abar, abar
        sbar = d.steering_bar_rad / self.scale_u
        L[self.rows_u, 4] = U[self.rows_u, 4] = -1.0 / self.scale_u
        L[self.rows_u, 8], U[self.rows_u, 8] = -sbar, sbar
        lo_row, hi_row = self.rows_applied
        ref = np.zeros(PARAMETERS)
        ref[:4] = -K / self.scale_rate
        ref[4], ref[6] = -1.0 / self.scale_rate, 1.0 / self.scale_rate
        L[lo_row], U[hi_row] = ref, ref
        L[lo_row, 7], U[hi_row, 7] = -1.0, 1.0
        fixed_l, fixed_u = self.l.copy(), self.u.copy()
        fixed_l[np.any(L != 0.0, axis=1)] = 0.0
        fixed_u[np.any(U != 0.0, axis=1)] = 0.0
        for a in (L, U, fixed_l, fixed_u):
            a.setflags(write=False)
        self.l_of_p, self.u_of_p, self.l_fixed, self.u_fixed = L, U, fixed_l, fixed_u

    def states(self, z: np.ndarray) -> np.ndarray:
        return z[self.ix_x:self.ix_u].reshape(self.N + 1, 4)

    def inputs(self, z: np.ndarray) -> np.ndarray:
        return z[self.ix_u:self.ix_u + self.N]


class RawSolution(NamedTuple):
    """What a backend returns: the nominal plan and the solver's own report.

    ``states`` (N+1, 4) and ``inputs`` (N,) are meaningful only when ``finite``; ``primal``
    gives the whole vector z of :class:`QpLayout` on demand (the activity report needs it,
    after the command has gone out; DAQP has to expand it from the condensed variables).
    """

    states: np.ndarray
    inputs: np.ndarray
    finite: bool
    status: SolveStatus
    iterations: int
    solve_time_s: float
    primal: Callable[[], np.ndarray]
