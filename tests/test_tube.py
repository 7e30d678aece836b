"""Sets: zonotope support against brute force, the RPI set, the terminal set, tightening."""

import itertools

import numpy as np
import pytest

from controller.law.disturbance import TABLE1_HALFWIDTH, DisturbanceBox
from controller.law.model import VehicleParams
from controller.law.mpc_config import MpcConfig, TubeKind
from controller.law.mpc_design import design_speed_point
from controller.law.tube import (
    EmptySetError,
    Polytope,
    Zonotope,
    invariance_violation,
    maximal_positively_invariant_set,
    mrpi_outer_approximation,
    reachable_sets,
    remove_redundant_halfspaces,
    tighten_two_sided,
)

W = np.array(TABLE1_HALFWIDTH)


@pytest.fixture(scope="module")
def design():
    """The paper design at 22 m/s (Table 1 W): its A_K is the closed loop of the tests."""
    return design_speed_point(VehicleParams(), DisturbanceBox(), MpcConfig(), 22.0)


def _vertices(Z: Zonotope) -> np.ndarray:
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=Z.n_generators)))
    return Z.center + signs @ Z.generators.T


def test_support_of_z_n_equals_brute_force_vertex_enumeration(design) -> None:
    Z4 = reachable_sets(design.A_K, Zonotope.box(W), 4)[-1]
    assert Z4.n_generators == 16
    vertices = _vertices(Z4)                       # 2^16 points
    rng = np.random.default_rng(0)
    directions = np.vstack([np.eye(4), -np.eye(4), rng.normal(size=(40, 4))])
    np.testing.assert_allclose(Z4.support(directions), (vertices @ directions.T).max(axis=0),
                               rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Z4.interval_halfwidths(), vertices.max(axis=0), rtol=1e-12)


def test_reachable_sets_follow_the_recursion(design) -> None:
    Wz = Zonotope.box(W)
    sets = reachable_sets(design.A_K, Wz, 5)
    assert sets[0].n_generators == 0
    rng = np.random.default_rng(1)
    a = rng.normal(size=(10, 4))
    for i in range(5):
        # h_{A Z (+) W}(a) = h_Z(A' a) + h_W(a)
        np.testing.assert_allclose(sets[i + 1].support(a),
                                   sets[i].support(a @ design.A_K) + Wz.support(a), rtol=1e-12)
        assert np.all(sets[i + 1].interval_halfwidths() >= sets[i].interval_halfwidths())


def test_gauge_is_one_on_vertices_and_above_one_outside() -> None:
    Z = Zonotope(np.array([1.0, -2.0]), np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.3]]))
    rng = np.random.default_rng(4)
    for a in rng.normal(size=(20, 2)):
        v = Z.center + Z.generators @ np.sign(Z.generators.T @ a)   # the support point along a
        assert Z.gauge(v) == pytest.approx(1.0, abs=1e-9)
        assert Z.contains(v)
        assert not Z.contains(Z.center + 1.01 * (v - Z.center))
    assert Z.gauge(Z.center) == pytest.approx(0.0, abs=1e-12)


def test_rpi_set_is_invariant_monte_carlo(design) -> None:
    """A_K z + w stays in F(alpha, s) for z sampled in F (vertices included) and w in W."""
    rpi = mrpi_outer_approximation(design.A_K, W, epsilon=0.2, max_terms=2000)
    F = rpi.set
    rng = np.random.default_rng(2)
    m = F.n_generators
    worst = 0.0
    for k in range(60):
        xi = rng.choice([-1.0, 1.0], size=m) if k % 2 else rng.uniform(-1, 1, m)
        z = F.center + F.generators @ xi
        w = rng.choice([-1.0, 1.0], size=4) * W if k % 3 else rng.uniform(-1, 1, 4) * W
        g = F.gauge(design.A_K @ z + w)
        worst = max(worst, g)
    assert worst <= 1.0 + 1e-7
    # and exactly, by support functions in many directions: h(A_K F (+) W) <= h(F)
    a = rng.normal(size=(500, 4))
    lhs = F.support(a @ design.A_K) + Zonotope.box(W).support(a)
    assert np.all(lhs <= F.support(a) * (1 + 1e-12) + 1e-15)


def test_rpi_parameters_satisfy_rakovic_conditions(design) -> None:
    eps = 0.05
    rpi = mrpi_outer_approximation(design.A_K, W, epsilon=eps, max_terms=2000)
    power = np.linalg.matrix_power(design.A_K, rpi.terms)
    # A^s W inside alpha W, and alpha / (1 - alpha) <= epsilon
    assert np.all(np.abs(power @ np.diag(W)).sum(axis=1) <= rpi.alpha * W * (1 + 1e-12))
    assert rpi.alpha / (1 - rpi.alpha) <= eps
    # F contains every reachable set Z_i (all are inside the minimal RPI set)
    Zs = reachable_sets(design.A_K, Zonotope.box(W), 60)
    a = np.vstack([np.eye(4), -np.eye(4)])
    for Z in Zs[1::10]:
        assert np.all(Z.support(a) <= rpi.set.support(a) + 1e-12)
    # one term fewer would not meet the accuracy
    power = np.linalg.matrix_power(design.A_K, rpi.terms - 1)
    alpha = np.max(np.abs(power @ np.diag(W)).sum(axis=1) / W)
    assert alpha / (1 - alpha) > eps


def test_rpi_needs_a_full_dimensional_w(design) -> None:
    with pytest.raises(ValueError, match="interior"):
        mrpi_outer_approximation(design.A_K, np.array([0.03, 0.0, 0.02, 0.01]), 0.1, 100)


def test_terminal_set_is_invariant_by_lp_certificate_and_by_sampling(design) -> None:
    Xf = design.terminal_set
    assert invariance_violation(design.A_K, Xf) <= 1e-9
    # sampled: points inside stay inside under x+ = A_K x for many steps
    lo = np.array([-Xf.support(-e) for e in np.eye(4)])
    hi = np.array([Xf.support(e) for e in np.eye(4)])
    rng = np.random.default_rng(3)
    pts = rng.uniform(lo, hi, size=(20000, 4))
    pts = pts[np.all(pts @ Xf.H.T <= Xf.b, axis=1)][:300]
    assert len(pts) >= 100
    for x in pts:
        for _ in range(50):
            x = design.A_K @ x
            assert Xf.contains(x, tol=1e-10)


def test_terminal_set_is_inside_the_tightened_constraints_for_the_design_curvature(design
                                                                                   ) -> None:
    Xf = design.terminal_set
    K = design.K[0]
    kf = design.terminal_curvature_1pm
    road = design.speed_mps**2 * kf
    steer = abs(design.steady_steering_per_curvature_rad_m) * kf
    rows = {"e_y": (np.eye(4)[0], design.lateral_error_bar_m),
            "e_psi": (np.eye(4)[2], design.heading_error_bar_rad),
            "a_y": (design.C + design.D * K, design.lateral_acceleration_bar_mps2 - road),
            "u": (K, design.steering_bar_rad - steer)}
    for name, (row, bound) in rows.items():
        assert Xf.support(row) <= bound + 1e-9, name
        assert Xf.support(-row) <= bound + 1e-9, name


def test_terminal_set_is_maximal(design) -> None:
    """Just outside any facet, the closed loop leaves the constraint set within finite time."""
    Xf = design.terminal_set
    f = 0.5
    K = design.K[0]
    rows = np.vstack([np.eye(4)[0], np.eye(4)[2], design.C + design.D * K, K])
    bounds = np.array([design.lateral_error_bar_m, design.heading_error_bar_rad,
                       (1 - f) * design.lateral_acceleration_bar_mps2,
                       (1 - f) * design.steering_bar_rad])
    from scipy.optimize import linprog
    for i in range(Xf.n_halfspaces):
        res = linprog(-Xf.H[i], A_ub=Xf.H, b_ub=Xf.b, bounds=[(None, None)] * 4, method="highs")
        x = res.x * 1.02
        left = False
        for _ in range(2000):
            if np.any(np.abs(rows @ x) > bounds * (1 + 1e-9)):
                left = True
                break
            x = design.A_K @ x
        assert left, f"facet {i}"


def test_maximal_set_of_a_simple_system_is_known() -> None:
    """x+ = 0.5 x in 1-D under |x| <= 1 is the interval itself; a rotation-contraction in 2-D
    under a box is cut by the rotated constraints and stays invariant."""
    poly, k = maximal_positively_invariant_set(np.array([[0.5]]), np.array([[1.0], [-1.0]]),
                                               np.array([1.0, 1.0]))
    assert k == 0 and poly.n_halfspaces == 2
    th = 0.6
    A = 0.95 * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    H = np.vstack([np.eye(2), -np.eye(2)])
    poly, k = maximal_positively_invariant_set(A, H, np.ones(4))
    assert k >= 1 and poly.n_halfspaces > 4
    assert invariance_violation(A, poly) <= 1e-9


def test_redundant_rows_are_removed() -> None:
    H = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0], [1.0, 1.0]])
    poly = remove_redundant_halfspaces(Polytope(H, np.array([1.0, 1.0, 1.0, 1.0, 5.0])))
    assert poly.n_halfspaces == 4


def test_tightening_is_exact_and_an_empty_set_is_refused_by_name() -> None:
    Z = Zonotope.box([0.1, 0.2])
    lo, hi = tighten_two_sided(np.array([[1.0, 1.0]]), np.array([-1.0]), np.array([1.0]), Z,
                               ["sum"])
    assert lo[0] == pytest.approx(-0.7) and hi[0] == pytest.approx(0.7)
    with pytest.raises(EmptySetError, match="'sum'"):
        tighten_two_sided(np.array([[1.0, 1.0]]), np.array([-0.2]), np.array([0.2]), Z, ["sum"])


def test_too_large_w_is_refused_with_the_constraint_named() -> None:
    big = DisturbanceBox(tuple(5 * v for v in TABLE1_HALFWIDTH))
    with pytest.raises(EmptySetError, match=r"constraint 'heading_error_max_rad' is empty"):
        design_speed_point(VehicleParams(), big, MpcConfig(), 22.0)
    # the rigorous tube with the paper's per-sample W: e_y of the minimal RPI set exceeds 1 m
    with pytest.raises(EmptySetError, match="lateral_error_max_m"):
        design_speed_point(VehicleParams(), DisturbanceBox(),
                           MpcConfig(tube=TubeKind.RIGOROUS), 22.0)
