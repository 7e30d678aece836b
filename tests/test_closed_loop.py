"""Closed loop on the linear error model, 2000 steps, with random and worst-case w in W.

The rigorous tube must stay feasible without slack at every step and keep the true state in X
(and the input in U, and the applied rate within the limit). The paper's Z_N variant is run the
same way and what it does is asserted as measured. DAQP solves the QPs (exactly, and quickly on
the rigorous QP, where OSQP often does not converge: see tests/test_mpc.py).
"""

from dataclasses import dataclass

import numpy as np
import pytest

from controller.law.disturbance import ContinuousDisturbance, DisturbanceBox
from controller.law.model import VehicleParams, steady_state
from controller.law.mpc import TubeMpc
from controller.law.mpc_config import MpcConfig, TubeKind
from controller.law.mpc_result import SolveStatus

pytest.importorskip("daqp")

SPEED = 22.0
STEPS = 2000
PARAMS = VehicleParams()


@dataclass(frozen=True)
class Run:
    steps: int
    not_solved: int
    fallbacks: int
    slack_steps: int
    left_x_steps: int
    worst_ratio: dict[str, float]


def _mpc(kind: TubeKind, W) -> TubeMpc:
    mpc = TubeMpc(PARAMS, W, MpcConfig(tube=kind, solver="daqp"))
    mpc.prepare([SPEED])
    return mpc


def _worst_w(mode: str, k: int, rng, x_next: np.ndarray, rows: np.ndarray, scale: np.ndarray,
             w: np.ndarray) -> np.ndarray:
    if mode == "random":
        return rng.uniform(-1.0, 1.0, 4) * w
    if mode == "blocks":            # a vertex of W held for 10 steps, then its opposite
        return w * (1.0 if (k // 10) % 2 else -1.0) * np.array([1.0, -1.0, 1.0, -1.0])
    # greedy: the vertex pushing the constraint closest to its bound further out
    ratios = np.abs(rows @ x_next) / scale
    i = int(np.argmax(ratios))
    direction = np.sign(rows[i] @ x_next) or 1.0
    return w * np.sign(rows[i]) * direction


def run(mpc: TubeMpc, W_true: np.ndarray, x0_dev: np.ndarray, kappa: float, mode: str,
        seed: int = 0) -> Run:
    """The closed loop x+ = Ad x + Bd delta + Ed Vx kappa + w with the raw MPC input."""
    d = mpc.design(SPEED)
    b = mpc.config.bounds
    Ad, Bd, Ed = d.discrete.Ad, d.discrete.Bd[:, 0], d.discrete.Ed[:, 0]
    ss = steady_state(d.model, kappa)
    rows = np.vstack([np.eye(4)[0], np.eye(4)[2], d.C + d.D * d.K[0]])
    scale = np.array([b.lateral_error_max_m, b.heading_error_max_rad,
                      b.lateral_acceleration_max_mps2])
    rng = np.random.default_rng(seed)
    mpc.reset()
    x = ss.state + x0_dev
    last = ss.steering_rad + float(d.K[0] @ x0_dev)
    not_solved = fallbacks = slack_steps = left = 0
    worst = dict.fromkeys(("e_y", "e_psi", "a_y", "delta", "rate"), 0.0)
    for k in range(STEPS):
        r = mpc.solve(x, SPEED, kappa, last)
        delta = r.delta_feedback_rad
        not_solved += r.status is not SolveStatus.SOLVED
        fallbacks += r.fallback
        slack_steps += r.slack.any
        dx = x - ss.state
        a_y = d.C @ dx + d.D * (delta - ss.steering_rad) + SPEED**2 * kappa
        ratio = {"e_y": abs(dx[0]) / b.lateral_error_max_m,
                 "e_psi": abs(dx[2]) / b.heading_error_max_rad,
                 "a_y": abs(a_y) / b.lateral_acceleration_max_mps2,
                 "delta": abs(delta) / b.steering_angle_max_rad,
                 "rate": abs(delta - last) / d.rate_step_rad}
        worst = {key: max(worst[key], v) for key, v in ratio.items()}
        left += max(ratio["e_y"], ratio["e_psi"], ratio["a_y"], ratio["delta"]) > 1.0 + 1e-9
        x_next = Ad @ x + Bd * delta + Ed * SPEED * kappa
        x = x_next + _worst_w(mode, k, rng, x_next - ss.state, rows, scale, W_true)
        last = delta
    return Run(STEPS, not_solved, fallbacks, slack_steps, left, worst)


@pytest.fixture(scope="module")
def rigorous() -> TubeMpc:
    return _mpc(TubeKind.RIGOROUS, ContinuousDisturbance())


def _largest_feasible_offset(mpc: TubeMpc, direction: np.ndarray, kappa: float) -> float:
    """Bisection on the scale of an initial deviation the QP accepts without any slack."""
    d = mpc.design(SPEED)
    ss = steady_state(d.model, kappa)
    lo, hi = 0.0, 1.0
    for _ in range(10):
        mid = (lo + hi) / 2.0
        mpc.reset()
        dev = mid * direction
        r = mpc.solve(ss.state + dev, SPEED, kappa, ss.steering_rad + float(d.K[0] @ dev))
        lo, hi = (mid, hi) if (not r.fallback and not r.slack.any) else (lo, mid)
    return lo


@pytest.mark.parametrize("mode", ["random", "blocks", "greedy"])
@pytest.mark.parametrize("at_design_curvature", [False, True])
def test_rigorous_tube_stays_feasible_and_in_x(rigorous: TubeMpc, mode: str,
                                               at_design_curvature: bool,
                                               record_property) -> None:
    d = rigorous.design(SPEED)
    kappa = d.terminal_curvature_1pm if at_design_curvature else 0.0
    direction = np.array([1.0, 0.0, 0.0, 0.0])
    scale = _largest_feasible_offset(rigorous, direction, kappa)
    assert scale > 0.05        # a real initial error: the nominal must move
    W_true = d.disturbance.as_array()
    result = run(rigorous, W_true, 0.9 * scale * direction, kappa, mode, seed=1)
    record_property("run", repr(result))
    assert result.not_solved == 0 and result.fallbacks == 0
    assert result.slack_steps == 0
    assert result.left_x_steps == 0
    assert result.worst_ratio["rate"] <= 1.0 + 1e-6
    # the start is near the edge of the feasible set: the constraints were really used
    assert max(result.worst_ratio["a_y"], result.worst_ratio["rate"]) > 0.4


def test_paper_variant_run_the_same_way(rigorous: TubeMpc, record_property) -> None:
    """Measured: with the same small W and start, the Z_N variant also stays in X here (its
    tightening is smaller, so it is less conservative), but nothing guarantees it: see below."""
    d = rigorous.design(SPEED)
    paper = _mpc(TubeKind.PAPER, ContinuousDisturbance())
    scale = _largest_feasible_offset(rigorous, np.array([1.0, 0.0, 0.0, 0.0]), 0.0)
    for mode in ("random", "blocks", "greedy"):
        result = run(paper, d.disturbance.as_array(), np.array([0.9 * scale, 0, 0, 0]), 0.0,
                     mode, seed=1)
        record_property(f"paper_{mode}", repr(result))
        assert result.fallbacks == 0
        assert result.left_x_steps == 0


def test_paper_variant_with_the_papers_own_w_leaves_x(record_property) -> None:
    """Measured: the paper's Table 1 box per sample, random w, from the path. Z_N is not robustly
    invariant and the steering rate is not in its tightening: the slack is used in most steps
    and the true lateral acceleration exceeds 0.4 g (up to several times) in hundreds of them,
    although every QP is solved."""
    paper = _mpc(TubeKind.PAPER, DisturbanceBox())
    W_true = paper.design(SPEED).disturbance.as_array()
    result = run(paper, W_true, np.zeros(4), 0.0, "random", seed=1)
    record_property("paper_table1", repr(result))
    assert result.not_solved == 0 and result.fallbacks == 0
    assert result.slack_steps > STEPS // 2
    assert result.left_x_steps > 100
    assert result.worst_ratio["a_y"] > 2.0
