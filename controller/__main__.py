"""Command line of the controller: ``python -m controller <subcommand>``.

Subcommands are registered in :data:`SUBCOMMANDS` as name -> (help, add_arguments, run); run
returns the exit code. ``run`` is the controller node on a CAN bus (controller.node.run), ``tube``
prints the offline design at one speed. (The solver benchmark is a tool of its own:
``python -m tools.qp_bench``.) Exit code 2 means bad input (a parameter file refused, a W too large
for the constraints), with the reason on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from controller.identify import actuator as identify_actuator
from controller.identify import residuals as identify_w
from controller.law.disturbance import DisturbanceBox
from controller.law.mpc_config import TubeKind
from controller.law.mpc_design import design_speed_point
from controller.law.tube import EmptySetError
from controller.node import run as node_run
from controller.node.params import ControllerParams, ParamsError, load_params


def _params(args: argparse.Namespace) -> ControllerParams:
    params = load_params(args.param) if args.param else ControllerParams()
    if getattr(args, "tube", None):
        params = replace(params, mpc=replace(params.mpc, tube=TubeKind(args.tube)))
    if getattr(args, "w_box", None):
        try:
            params = replace(params, disturbance=DisturbanceBox(tuple(args.w_box)))
        except ValueError as exc:
            raise ParamsError(f"--w-box: {exc}") from None
    return params


def _tube_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--speed", type=float, required=True, help="longitudinal speed Vx [m/s] (> 0)")
    p.add_argument("--tube", choices=[k.value for k in TubeKind], default=None,
                   help="tube kind (default: the parameter file's, else paper)")
    p.add_argument("--param", metavar="FILE.toml", help="controller parameter file")
    p.add_argument("--w-box", type=float, nargs=4, metavar=("EY", "DEY", "EPSI", "DEPSI"),
                   help="per-sample W half-widths [m, m/s, rad, rad/s] instead of the file's")
    p.add_argument("--json", action="store_true", help="print JSON (default: a short summary)")


def tube_report(params: ControllerParams, speed_mps: float) -> dict[str, object]:
    """The offline design at exactly ``speed_mps`` as plain JSON-able values (units in names)."""
    t0 = time.perf_counter()
    d = design_speed_point(params.vehicle, params.disturbance, params.mpc, speed_mps)
    build_s = time.perf_counter() - t0
    eye = np.eye(4)
    z_plus = d.tube_set.support(eye)
    z_minus = d.tube_set.support(-eye)
    b = params.mpc.bounds
    return {
        "speed_mps": speed_mps,
        "tube": d.tube.value,
        "horizon": params.mpc.horizon,
        "sample_time_s": params.mpc.sample_time_s,
        "discretisation": params.mpc.discretisation,
        "Ad": d.discrete.Ad.tolist(),
        "Bd": d.discrete.Bd[:, 0].tolist(),
        "K": d.K[0].tolist(),
        "P": d.P.tolist(),
        "eig_abs_AK": sorted(np.abs(np.linalg.eigvals(d.A_K)).tolist(), reverse=True),
        "w_box": list(d.disturbance.halfwidth),
        "tube_generators": d.tube_set.n_generators,
        "rpi_alpha": d.rpi_alpha,
        "rpi_terms": d.rpi_terms,
        "z_halfwidth": [max(a, c) for a, c in zip(z_plus.tolist(), z_minus.tolist(),
                                                  strict=True)],
        "u_tightening_rad": d.margin.steering_rad,
        "lateral_acceleration_tightening_mps2": d.margin.lateral_acceleration_mps2,
        "x_bound": {"lateral_error_m": b.lateral_error_max_m,
                    "heading_error_rad": b.heading_error_max_rad,
                    "lateral_acceleration_mps2": b.lateral_acceleration_max_mps2},
        "x_bar": {"lateral_error_m": d.lateral_error_bar_m,
                  "heading_error_rad": d.heading_error_bar_rad,
                  "lateral_acceleration_mps2": d.lateral_acceleration_bar_mps2},
        "u_bound_rad": b.steering_angle_max_rad,
        "u_bar": d.steering_bar_rad,
        "rate_step_rad": d.rate_step_rad,
        "terminal_halfspaces": d.terminal_set.n_halfspaces,
        "terminal_determinedness": d.terminal_determinedness,
        "terminal_curvature_1pm": d.terminal_curvature_1pm,
        "steady_steering_per_curvature_rad_m": d.steady_steering_per_curvature_rad_m,
        "steady_heading_per_curvature_rad_m": d.steady_heading_per_curvature_rad_m,
        "vehicle": {f: getattr(params.vehicle, f) for f in params.vehicle.__dataclass_fields__},
        "build_time_s": build_s,
    }


def _tube_run(args: argparse.Namespace) -> int:
    if not np.isfinite(args.speed) or args.speed <= 0.0:
        print(f"error: --speed must be finite and > 0 m/s, got {args.speed}", file=sys.stderr)
        return 2
    try:
        report = tube_report(_params(args), args.speed)
    except (ParamsError, EmptySetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"{report['tube']} tube at {report['speed_mps']} m/s, N = {report['horizon']}: "
              f"K = {np.round(report['K'], 4).tolist()}, |eig A_K| <= "
              f"{report['eig_abs_AK'][0]:.4f}")
        print(f"  tube half-widths {np.round(report['z_halfwidth'], 4).tolist()}, "
              f"input tightening {report['u_tightening_rad']:.4f} rad")
        print(f"  x_bar {report['x_bar']}, u_bar {report['u_bar']:.4f} rad, terminal set "
              f"{report['terminal_halfspaces']} half-spaces")
    return 0


SUBCOMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None],
                             Callable[[argparse.Namespace], int]]] = {
    "run": ("run the controller node on a CAN bus (the 50 Hz loop)", node_run.add_arguments,
            node_run.main),
    "tube": ("print the offline tube design at one speed", _tube_arguments, _tube_run),
    "identify-actuator": ("fit the steering actuator's dead time and lag to bus frames",
                          identify_actuator.add_arguments, identify_actuator.main),
    "identify-w": ("the residual box W of the tubesteer model from recordings",
                   identify_w.add_arguments, identify_w.main),
}


def build_parser() -> argparse.ArgumentParser:
    """The parser with one sub-parser per entry of :data:`SUBCOMMANDS`."""
    parser = argparse.ArgumentParser(prog="python -m controller", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (help_text, add_arguments, run) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        add_arguments(p)
        p.set_defaults(run=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.run(args))


if __name__ == "__main__":
    sys.exit(main())
