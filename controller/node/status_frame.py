"""ControllerStatus: what one cycle's record says on the bus, in the DBC's signals and units."""

from __future__ import annotations

import math

from controller.law.mpc_result import SolveStatus
from controller.node.cycle_record import CycleRecord
from dbc.codec import VehicleDatabase

#: DBC value table of ControllerStatus.SolverStatus
SOLVER_STATUS_CODE = {
    None: 0,
    SolveStatus.SOLVED: 1,
    SolveStatus.SOLVED_INACCURATE: 2,
    SolveStatus.MAX_ITERATIONS: 3,
    SolveStatus.OVER_BUDGET: 3,
    SolveStatus.TIME_LIMIT: 3,
    SolveStatus.INFEASIBLE: 4,
    SolveStatus.SOLVER_ERROR: 5,
    SolveStatus.NON_FINITE_INPUT: 6,
    SolveStatus.NON_FINITE_SOLUTION: 6,
}
#: SolverStatus of a cycle whose plan is the shifted previous one
SOLVER_STATUS_FALLBACK = 5


class StatusValues:
    """The ControllerStatus signal values of a CycleRecord; the estimate and the solve time
    clamped to the DBC's ranges (a frame the codec would refuse is never packed)."""

    def __init__(self, db: VehicleDatabase) -> None:
        self._lateral_error_range = db.signal_range("ControllerStatus", "LateralErrorEst")
        self._solve_time_range = db.signal_range("ControllerStatus", "SolveTime")

    def __call__(self, rec: CycleRecord) -> dict[str, float]:
        mpc = rec.mpc
        active = 0
        if mpc is not None:
            a = mpc.active
            active = (int(a.lateral_error) | int(a.heading_error) << 1
                      | int(a.lateral_acceleration) << 2
                      | int(a.input_bound or a.rate or a.applied_rate) << 3)
        status_code = 0 if mpc is None else (
            SOLVER_STATUS_FALLBACK if mpc.fallback
            else SOLVER_STATUS_CODE.get(mpc.status, SOLVER_STATUS_FALLBACK))
        lo, hi = self._lateral_error_range
        e_y = float(rec.estimate[0])
        e_y = e_y if math.isfinite(e_y) else 0.0
        solve_lo, solve_hi = self._solve_time_range
        solve_time = 0.0 if mpc is None else mpc.wall_time_s
        return {"ControllerMode": int(rec.mode), "FaultReason": int(rec.reason),
                "SolverStatus": status_code,
                "SolveTime": min(max(solve_time, solve_lo), solve_hi),
                "LateralErrorEst": min(max(e_y, lo), hi),
                "ActiveConstraints": active,
                "SlackUsed": int(mpc is not None and mpc.slack.any)}
