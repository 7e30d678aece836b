"""Sets for the tube MPC: zonotopes, reachable sets, tightening, invariant sets (EQUATIONS.md s. 3).

Everything here is pure linear algebra on the deviation state dx = x - x_ss of the error model,
dx = [e_y, de_y/dt, e_psi, de_psi/dt] in [m, m/s, rad, rad/s]; the functions do not know that and
work in any dimension.

* :class:`Zonotope` (centre c, generator matrix G: {c + G xi : |xi|_inf <= 1}) is closed under
  linear maps and Minkowski sums, and its support function is exact and cheap:
  h(a) = a.c + sum_j |a.g_j|. A box W is a zonotope, so every reachable set
  Z_{i+1} = A_K Z_i (+) W (paper eq. 20) is one, with generators A_K^j diag(w).
* Tightening of a half-space a.x <= b by a set Z (the Pontryagin difference of eq. 21) is
  b - h_Z(a), exact for every half-space.
* :func:`mrpi_outer_approximation` is Rakovic, Kerrigan, Kouramas and Mayne, "Invariant
  approximations of the minimal robust positively invariant set", IEEE TAC 50(3), 2005: with
  A^s W subset of alpha W and alpha < 1, F(alpha, s) = (1 - alpha)^-1 (W (+) A W (+) ... (+)
  A^(s-1) W) is robustly positively invariant and contains the minimal RPI set F_inf. This set,
  not the paper's Z_N, is the one that makes the tube argument (and recursive feasibility) hold:
  Z_N is only the set reached after N steps from an exact start and A_K Z_N (+) W is not inside
  it.
* :func:`maximal_positively_invariant_set` is Gilbert and Tan, "Linear systems with state and
  control constraints: the theory and application of maximal output admissible sets", IEEE TAC
  36(9), 1991, with linear programs (SciPy's HiGHS) for the redundancy checks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog


class EmptySetError(ValueError):
    """A tightened constraint set is empty (the disturbance set is too large for it)."""


def _frozen_array(value: np.ndarray | list | tuple, name: str, ndim: int) -> np.ndarray:
    arr = np.array(value, dtype=float)
    if arr.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimension(s), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Zonotope:
    """The set {center + generators @ xi : every |xi_j| <= 1}.

    ``center`` has shape (n,), ``generators`` shape (n, m); m = 0 is a single point. Units are
    those of the state it lives in.
    """

    center: np.ndarray
    generators: np.ndarray

    def __post_init__(self) -> None:
        c = _frozen_array(self.center, "Zonotope.center", 1)
        g = _frozen_array(self.generators, "Zonotope.generators", 2)
        if g.shape[0] != c.shape[0]:
            raise ValueError(f"Zonotope.generators has {g.shape[0]} rows, centre has {c.shape[0]}")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "generators", g)

    @classmethod
    def box(cls, halfwidth: np.ndarray | list | tuple) -> Zonotope:
        """The axis-aligned box {|x_i| <= halfwidth_i} centred at the origin."""
        h = np.asarray(halfwidth, dtype=float)
        if h.ndim != 1 or np.any(h < 0.0) or not np.all(np.isfinite(h)):
            raise ValueError(f"box half-widths must be a finite non-negative vector, got {h!r}")
        return cls(np.zeros(h.size), np.diag(h))

    @classmethod
    def point(cls, x: np.ndarray | list | tuple) -> Zonotope:
        """The single point x (a zonotope without generators)."""
        x = np.asarray(x, dtype=float)
        return cls(x, np.zeros((x.size, 0)))

    @property
    def dim(self) -> int:
        return int(self.center.size)

    @property
    def n_generators(self) -> int:
        return int(self.generators.shape[1])

    def linear_map(self, M: np.ndarray) -> Zonotope:
        """{M z : z in self}; M of shape (k, n) gives a zonotope in k dimensions."""
        M = np.atleast_2d(np.asarray(M, dtype=float))
        return Zonotope(M @ self.center, M @ self.generators)

    def minkowski_sum(self, other: Zonotope) -> Zonotope:
        """{a + b : a in self, b in other}: centres add, generator lists concatenate."""
        if other.dim != self.dim:
            raise ValueError(f"Minkowski sum of a {self.dim}-D and a {other.dim}-D zonotope")
        return Zonotope(self.center + other.center,
                        np.hstack([self.generators, other.generators]))

    def scaled(self, factor: float) -> Zonotope:
        """{factor z : z in self}, the scaling about the origin."""
        return Zonotope(factor * self.center, factor * self.generators)

    def support(self, directions: np.ndarray) -> np.ndarray | float:
        """h(a) = max over the set of a.z, for one direction (n,) or each row of (k, n)."""
        d = np.asarray(directions, dtype=float)
        value = d @ self.center + np.abs(d @ self.generators).sum(axis=-1)
        return float(value) if d.ndim == 1 else value

    def interval_halfwidths(self) -> np.ndarray:
        """Half-widths of the smallest axis-aligned box around the centre containing the set."""
        return np.abs(self.generators).sum(axis=1)

    def gauge(self, x: np.ndarray) -> float:
        """min |xi|_inf with center + G xi = x (an LP); x is in the set iff the gauge is <= 1.

        Returns inf when x is not in the affine hull of the set.
        """
        x = np.asarray(x, dtype=float)
        n, m = self.generators.shape
        if m == 0:
            return 0.0 if np.allclose(x, self.center, rtol=0.0, atol=1e-12) else np.inf
        # variables (xi, t): minimise t subject to G xi = x - c and -t <= xi_j <= t
        cost = np.zeros(m + 1)
        cost[-1] = 1.0
        eye = np.eye(m)
        ones = np.ones((m, 1))
        A_ub = np.block([[eye, -ones], [-eye, -ones]])
        b_ub = np.zeros(2 * m)
        A_eq = np.hstack([self.generators, np.zeros((n, 1))])
        res = linprog(cost, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=x - self.center,
                      bounds=[(None, None)] * m + [(0.0, None)], method="highs")
        return float(res.x[-1]) if res.status == 0 else np.inf

    def contains(self, x: np.ndarray, tol: float = 1e-9) -> bool:
        """Whether x lies in the set, up to a relative tolerance on the gauge."""
        return self.gauge(x) <= 1.0 + tol


def reachable_sets(A_K: np.ndarray, W: Zonotope, horizon: int) -> list[Zonotope]:
    """Z_0 = {0}, Z_{i+1} = A_K Z_i (+) W for i = 0 .. horizon-1 (paper eq. 20).

    Returns the list [Z_0, ..., Z_horizon]; Z_i has i * W.n_generators generators.
    """
    if horizon < 0:
        raise ValueError(f"horizon must be >= 0, got {horizon}")
    sets = [Zonotope.point(np.zeros(W.dim))]
    for _ in range(horizon):
        sets.append(sets[-1].linear_map(A_K).minkowski_sum(W))
    return sets


def tighten_two_sided(rows: np.ndarray, lower: np.ndarray, upper: np.ndarray, Z: Zonotope,
                      names: list[str] | tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Tighten lower_i <= rows_i . x <= upper_i so it holds for x + z, every z in Z.

    Returns (lower + h_Z(-rows), upper - h_Z(rows)). Raises :class:`EmptySetError` naming the
    first constraint whose tightened interval is empty or a single point.
    """
    rows = np.atleast_2d(np.asarray(rows, dtype=float))
    lo = np.asarray(lower, dtype=float) + Z.support(-rows)
    hi = np.asarray(upper, dtype=float) - Z.support(rows)
    for i in range(rows.shape[0]):
        if not lo[i] < hi[i]:
            raise EmptySetError(
                f"tightened constraint {names[i]!r} is empty: the tube needs "
                f"{Z.support(rows[i]):.6g} of its room, the bounds are [{lower[i]:.6g}, "
                f"{upper[i]:.6g}]; the disturbance set W is too large for this constraint")
    return lo, hi


@dataclass(frozen=True, eq=False)
class RpiSet:
    """Outer approximation F(alpha, s) of the minimal robust positively invariant set."""

    set: Zonotope
    alpha: float
    terms: int
    epsilon: float


def mrpi_outer_approximation(A_K: np.ndarray, w_halfwidth: np.ndarray, epsilon: float,
                             max_terms: int) -> RpiSet:
    """F(alpha, s) of Rakovic et al. 2005 for x+ = A_K x + w, w in the box {|w_i| <= w_halfwidth_i}.

    s is the smallest number of terms with alpha(s) / (1 - alpha(s)) <= epsilon, where alpha(s)
    is the smallest alpha with A_K^s W inside alpha W. Then F_inf is inside F(alpha, s), F(alpha,
    s) is robustly positively invariant (A_K F (+) W inside F, Rakovic et al. Theorem 1), and,
    because F_s is inside F_inf, F(alpha, s) is inside (1 + epsilon) F_inf: epsilon is the
    relative accuracy. Needs 0 in the interior of W (every half-width > 0) and A_K Schur stable.
    """
    w = np.asarray(w_halfwidth, dtype=float)
    if w.ndim != 1 or not np.all(np.isfinite(w)) or np.any(w <= 0.0):
        raise ValueError("the minimal RPI approximation needs every W half-width > 0 "
                         f"(0 in the interior of W, Rakovic et al. 2005), got {w!r}")
    if not epsilon > 0.0:
        raise ValueError(f"epsilon must be > 0, got {epsilon!r}")
    rho = float(np.max(np.abs(np.linalg.eigvals(A_K))))
    if rho >= 1.0:
        raise ValueError(f"A_K is not Schur stable (spectral radius {rho:.6g})")
    Wg = np.diag(w)
    power = np.eye(w.size)
    generators = []
    for s in range(1, max_terms + 1):
        generators.append(power @ Wg)
        power = A_K @ power
        # A^s W is inside alpha W iff its support along each +/- e_j is <= alpha w_j
        alpha = float(np.max(np.abs(power @ Wg).sum(axis=1) / w))
        if alpha < 1.0 and alpha / (1.0 - alpha) <= epsilon:
            F_s = Zonotope(np.zeros(w.size), np.hstack(generators))
            return RpiSet(set=F_s.scaled(1.0 / (1.0 - alpha)), alpha=alpha, terms=s,
                          epsilon=epsilon)
    raise ValueError(f"no RPI approximation within {max_terms} terms at epsilon {epsilon} "
                     f"(spectral radius of A_K {rho:.6g}); raise max_terms or epsilon")


@dataclass(frozen=True, eq=False)
class Polytope:
    """The set {x : H x <= b}; H has shape (k, n)."""

    H: np.ndarray
    b: np.ndarray

    def __post_init__(self) -> None:
        H = _frozen_array(self.H, "Polytope.H", 2)
        b = _frozen_array(self.b, "Polytope.b", 1)
        if H.shape[0] != b.shape[0]:
            raise ValueError(f"Polytope.H has {H.shape[0]} rows, b has {b.shape[0]}")
        object.__setattr__(self, "H", H)
        object.__setattr__(self, "b", b)

    @property
    def n_halfspaces(self) -> int:
        return int(self.b.size)

    def contains(self, x: np.ndarray, tol: float = 1e-9) -> bool:
        """Whether H x <= b + tol (tol in the units of b)."""
        return bool(np.all(self.H @ np.asarray(x, dtype=float) <= self.b + tol))

    def support(self, direction: np.ndarray) -> float:
        """max over the set of direction . x (an LP); inf if unbounded in that direction."""
        return _maximise(np.asarray(direction, dtype=float), self.H, self.b)


def _maximise(c: np.ndarray, H: np.ndarray, b: np.ndarray) -> float:
    """max c.x subject to H x <= b; +inf when unbounded, -inf when infeasible."""
    bounds = [(None, None)] * c.size
    res = linprog(-c, A_ub=H, b_ub=b, bounds=bounds, method="highs")
    if res.status == 2:
        # HiGHS's presolve can answer "infeasible or unbounded" (reported as infeasible) for an
        # unbounded problem; ask again without it
        res = linprog(-c, A_ub=H, b_ub=b, bounds=bounds, method="highs",
                      options={"presolve": False})
    if res.status == 0:
        return float(-res.fun)
    if res.status == 3:
        return np.inf
    if res.status == 2:
        # every set here contains the origin; an infeasible verdict then means unbounded
        return np.inf if np.all(b >= 0.0) else -np.inf
    raise RuntimeError(f"linear program failed: {res.message}")


def _bounding_box(H: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) corners of the smallest box containing {H x <= b}, by 2n LPs."""
    n = H.shape[1]
    eye = np.eye(n)
    upper = np.array([_maximise(eye[i], H, b) for i in range(n)])
    lower = np.array([-_maximise(-eye[i], H, b) for i in range(n)])
    return lower, upper


def remove_redundant_halfspaces(poly: Polytope, tol: float = 1e-9) -> Polytope:
    """Drop each row that the remaining rows already imply (one LP per row)."""
    keep = list(range(poly.n_halfspaces))
    for i in range(poly.n_halfspaces):
        others = [j for j in keep if j != i]
        if not others:
            continue
        value = _maximise(poly.H[i], poly.H[others], poly.b[others])
        if value <= poly.b[i] + tol * max(1.0, abs(poly.b[i])):
            keep = others
    return Polytope(poly.H[keep], poly.b[keep])


def maximal_positively_invariant_set(A: np.ndarray, H: np.ndarray, b: np.ndarray,
                                     max_steps: int = 1000, tol: float = 1e-9
                                     ) -> tuple[Polytope, int]:
    """The largest set inside {H x <= b} that x+ = A x never leaves (Gilbert and Tan 1991).

    O_k = {x : H A^j x <= b, j = 0..k}; a row of H A^(k+1) is added only if an LP shows it cuts
    O_k (rows certified redundant by the bounding box of O_0, which contains every O_k, need no
    LP). When no row is added,
    O_k is the maximal positively invariant set and k its determinedness index. Returns the set
    with redundant rows removed, and k. Needs b > 0 (the origin in the interior) and A Schur
    stable; the set {H x <= b} must be bounded for finite determination.
    """
    A = np.asarray(A, dtype=float)
    H = np.atleast_2d(np.asarray(H, dtype=float))
    b = np.asarray(b, dtype=float)
    if np.any(b <= 0.0):
        raise EmptySetError(f"constraint offsets must be > 0 (origin inside), got {b!r}")
    rho = float(np.max(np.abs(np.linalg.eigvals(A))))
    if rho >= 1.0:
        raise ValueError(f"closed loop is not Schur stable (spectral radius {rho:.6g})")
    current = remove_redundant_halfspaces(Polytope(H, b), tol)
    H_c, b_c = current.H, current.b
    lower, upper = _bounding_box(H_c, b_c)
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
        raise ValueError("the constraint set is unbounded; finite determination needs it bounded")
    centre, half = (upper + lower) / 2.0, (upper - lower) / 2.0
    power = A.copy()
    for k in range(1, max_steps + 1):
        candidates = H @ power
        box_max = candidates @ centre + np.abs(candidates) @ half
        new_rows, new_b = [], []
        for i in np.flatnonzero(box_max > b + tol * np.maximum(1.0, np.abs(b))):
            value = _maximise(candidates[i], H_c, b_c)
            if value > b[i] + tol * max(1.0, abs(b[i])):
                new_rows.append(candidates[i])
                new_b.append(b[i])
        if not new_rows:
            return remove_redundant_halfspaces(Polytope(H_c, b_c), tol), k - 1
        H_c = np.vstack([H_c, np.array(new_rows)])
        b_c = np.concatenate([b_c, np.array(new_b)])
        power = power @ A
    raise RuntimeError(f"maximal positively invariant set not determined within {max_steps} "
                       "steps")


def invariance_violation(A: np.ndarray, poly: Polytope) -> float:
    """max over rows i of (max over x in poly of H_i A x) - b_i, by one LP per row.

    A value <= 0 (up to LP tolerance) certifies that A maps the polytope into itself.
    """
    HA = poly.H @ np.asarray(A, dtype=float)
    return max(_maximise(HA[i], poly.H, poly.b) - poly.b[i] for i in range(poly.n_halfspaces))
