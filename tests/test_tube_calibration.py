"""tools.tube_calibration: what it records of a plan is the plan's a_y and the tube's margin,
the solve it wraps is the MPC's own again afterwards, and its coverage counts the plans whose
miss is within the margin."""

from __future__ import annotations

import math

import numpy as np

from controller.law.actuator_model import ActuatorModel
from controller.law.lookahead_config import LookaheadConfig
from controller.law.lookahead_mpc import LookaheadMpc
from controller.law.model import VehicleParams
from tools.tube_calibration import PlanRecorder, table_rows


def test_the_recorder_keeps_each_solve_s_plan_a_y_and_margin_and_then_steps_aside() -> None:
    original = LookaheadMpc.solve
    mpc = LookaheadMpc(VehicleParams(), ActuatorModel(), LookaheadConfig())
    speed = 22.0
    design = mpc.design_at(speed)
    r = speed * np.full(mpc.config.horizon + 1, 0.006)
    z0 = np.array([-0.3, 0.0, 0.0, 0.0, 0.0])
    cov = np.diag([1e-4, 1e-3, 1e-5, 1e-4, 0.0, 1e-2])
    with PlanRecorder() as recorder:
        result = mpc.solve(z0, r, 0.2, 0.0, speed, cov)
        bad = mpc.solve(np.full(5, math.nan), r, 0.2, 0.0, speed, cov)
    assert LookaheadMpc.solve is original
    assert len(recorder.solves) == 2 and recorder.solves[1] is None and bad.fallback
    stages, ay, margin = recorder.solves[0]
    np.testing.assert_array_equal(stages, design.ay_stages)
    # the plan's a_y from the model's own states
    N = mpc.config.horizon
    p = np.concatenate((z0, r, np.full(N + 1, 0.2), np.zeros(N + 1), [0.0, 1.0]))
    v = result.nominal_inputs[design.blocks.argmax(axis=0)]
    states = (design.Su @ v + design.Zp @ p).reshape(N, 5)
    expected = states @ design.model.Ca + design.model.ca_r * r[1:] + 0.2
    np.testing.assert_allclose(ay, expected[stages - 1], atol=1e-9)
    np.testing.assert_allclose(margin, mpc.lateral_acceleration_margin(design, cov)[stages - 1])
    assert margin[0] == result.tube_margin.lateral_acceleration_mps2


def test_coverage_is_the_share_of_misses_within_the_margin() -> None:
    by_stage = {4: [(0.1, 0.5), (-0.6, 0.5), (0.49, 0.5), (-0.2, 0.5)],
                10: [(1.0, 0.5), (0.0, 0.5)]}
    rows = {r["stage"]: r for r in table_rows("x", by_stage, 60)}
    assert set(rows) == {4, 10}
    assert rows[4]["coverage"] == 0.75 and rows[4]["plans"] == 4
    assert rows[4]["miss_max_mps2"] == 0.6 and rows[10]["coverage"] == 0.5
