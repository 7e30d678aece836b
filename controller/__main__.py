"""Command line of the controller: ``python -m controller <subcommand>``.

Subcommands are registered in :data:`SUBCOMMANDS` as name -> (help, description, add_arguments,
run); run returns the exit code; ``--help`` shows :data:`DESCRIPTION` and each subcommand's
description, not this docstring. ``run`` is the controller node on a CAN bus
(controller.node.run), ``tube`` prints the offline design at one speed, ``identify-actuator``,
``identify-vehicle``, ``identify-pose-latency`` and ``identify-w`` are controller.identify's.
(The solver benchmark is a tool of its own: ``python -m tools.qp_bench``.) Exit code 2 means
bad input (a parameter file refused, a W too large for the constraints), with the reason on
stderr.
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
from controller.identify import pose_latency as identify_pose_latency
from controller.identify import residuals as identify_w
from controller.identify import vehicle as identify_vehicle
from controller.law.disturbance import DisturbanceBox
from controller.law.lookahead_mpc import LookaheadMpc
from controller.law.mpc_config import PROFILES, TubeKind
from controller.law.mpc_design import design_speed_point
from controller.law.tube import EmptySetError
from controller.node import log_setup
from controller.node import prepare as node_prepare
from controller.node import run as node_run
from controller.node.identity import package_version
from controller.node.params import ControllerParams, ParamsError

#: what ``python -m controller --help`` says
DESCRIPTION = (
    "The lateral controller: run it on a CAN bus, inspect its offline tube design, or identify "
    "its actuator, car and disturbance models from recordings. Bad input (a parameter file "
    "refused, a W too large for the constraints) exits with status 2 and the reason on stderr.")

TUBE_DESCRIPTION = (
    "Print the offline design of the controller's MPC at one speed: the feedback gain, the "
    "tube's margins on the constraints and whether the tube exists, for the profile and the "
    "parameter file given (--json for every number).")


def _params(args: argparse.Namespace) -> ControllerParams:
    params = node_run.with_tube_argument(node_run.load_config(args.param, args.profile),
                                         getattr(args, "tube", None))
    if getattr(args, "w_box", None):
        try:
            params = replace(params, disturbance=DisturbanceBox(tuple(args.w_box)))
        except ValueError as exc:
            raise ParamsError(f"--w-box: {exc}") from None
    return params


def _tube_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--speed", type=float, required=True, metavar="MPS",
                   help=f"longitudinal speed Vx [m/s] (> 0, <= {node_run.MAX_SPEED_MPS:g})")
    p.add_argument("--profile", choices=PROFILES, default=None,
                   help="controller profile (default: the parameter file's, else tubesteer)")
    p.add_argument("--tube", choices=[k.value for k in TubeKind], default=None,
                   help=f"tube of the profile's MPC ({node_run.profile_tubes_text()}; default: "
                        "the parameter file's, else the profile's)")
    p.add_argument("--config", "--param", dest="param", metavar="FILE.toml",
                   help="controller parameter file")
    p.add_argument("--w-box", type=float, nargs=4, metavar=("EY", "DEY", "EPSI", "DEPSI"),
                   help="per-sample W half-widths [m, m/s, rad, rad/s] instead of the file's")
    p.add_argument("--json", action="store_true", help="print JSON (default: a short summary)")


def lookahead_tube_report(params: ControllerParams, speed_mps: float) -> dict[str, object]:
    """The tubesteer profile's design at the grid speed nearest ``speed_mps``: the margins its
    tube takes off |a_y| and |delta| at each stage of the horizon, and whether the tube exists
    (every margin below its bound). A probabilistic margin is the quantile of the residuals'
    share alone, z_q sqrt(var_k); the filter's share is added per cycle."""
    t0 = time.perf_counter()
    cfg = params.lookahead
    mpc = LookaheadMpc(params.vehicle, params.actuator, cfg)
    d = mpc.design_at(speed_mps)
    build_s = time.perf_counter() - t0
    margin_ay = mpc.lateral_acceleration_margin(d)
    margin_angle = np.asarray(d.margin_angle, dtype=float)
    dm = d.model.discrete(cfg.sample_time_s)
    a_k = dm.Ad + np.outer(dm.Bu, d.K)
    exists = bool(np.all(margin_ay < cfg.lateral_acceleration_max_mps2)
                  and np.all(margin_angle < cfg.steering_angle_max_rad))
    return {
        "profile": "tubesteer",
        "speed_mps": speed_mps,
        "grid_speed_mps": d.speed_mps,
        "tube": cfg.tube.value,
        "horizon": cfg.horizon,
        "sample_time_s": cfg.sample_time_s,
        "quantile": cfg.quantile if cfg.tube is TubeKind.PROBABILISTIC else None,
        "w_halfwidth": list(cfg.w_halfwidth),
        "K": np.asarray(d.K, dtype=float).tolist(),
        "eig_abs_AK": sorted(np.abs(np.linalg.eigvals(a_k)).tolist(), reverse=True),
        "margin_ay_mps2": margin_ay.tolist(),
        "margin_angle_rad": margin_angle.tolist(),
        "lateral_acceleration_max_mps2": cfg.lateral_acceleration_max_mps2,
        "steering_angle_max_rad": cfg.steering_angle_max_rad,
        "tube_exists": exists,
        "actuator": {"dead_time_s": params.actuator.dead_time_s,
                     "time_constant_s": params.actuator.time_constant_s},
        "vehicle": {f: getattr(params.vehicle, f) for f in params.vehicle.__dataclass_fields__},
        "build_time_s": build_s,
    }


def tube_report(params: ControllerParams, speed_mps: float) -> dict[str, object]:
    """The offline design at exactly ``speed_mps`` as plain JSON-able values (units in names):
    the paper profile's tube MPC, or the tubesteer profile's (:func:`lookahead_tube_report`)."""
    if params.profile == "tubesteer":
        return lookahead_tube_report(params, speed_mps)
    t0 = time.perf_counter()
    d = design_speed_point(params.vehicle, params.disturbance, params.mpc, speed_mps)
    build_s = time.perf_counter() - t0
    eye = np.eye(4)
    z_plus = d.tube_set.support(eye)
    z_minus = d.tube_set.support(-eye)
    b = params.mpc.bounds
    return {
        "profile": "paper",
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
    if not (np.isfinite(args.speed) and 0.0 < args.speed <= node_run.MAX_SPEED_MPS):
        print(f"error: --speed must be finite, > 0 and <= {node_run.MAX_SPEED_MPS:g} m/s, got "
              f"{args.speed}", file=sys.stderr)
        return 2
    try:
        report = tube_report(_params(args), args.speed)
    except (ParamsError, EmptySetError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report, indent=2))
    elif report["profile"] == "tubesteer":
        ay, ang = report["margin_ay_mps2"], report["margin_angle_rad"]
        print(f"tubesteer {report['tube']} tube at {report['speed_mps']} m/s (grid "
              f"{report['grid_speed_mps']} m/s), N = {report['horizon']}: K = "
              f"{np.round(report['K'], 4).tolist()}, |eig A_K| <= {report['eig_abs_AK'][0]:.4f}")
        print(f"  a_y margin {ay[0]:.3f} .. {max(ay):.3f} m/s^2 of "
              f"{report['lateral_acceleration_max_mps2']:.3f}, angle margin {ang[0]:.4f} .. "
              f"{max(ang):.4f} rad of {report['steering_angle_max_rad']:.4f}")
        print(f"  tube {'exists' if report['tube_exists'] else 'DOES NOT EXIST'} "
              "(every margin below its bound)")
    else:
        print(f"{report['tube']} tube at {report['speed_mps']} m/s, N = {report['horizon']}: "
              f"K = {np.round(report['K'], 4).tolist()}, |eig A_K| <= "
              f"{report['eig_abs_AK'][0]:.4f}")
        print(f"  tube half-widths {np.round(report['z_halfwidth'], 4).tolist()}, "
              f"input tightening {report['u_tightening_rad']:.4f} rad")
        print(f"  x_bar {report['x_bar']}, u_bar {report['u_bar']:.4f} rad, terminal set "
              f"{report['terminal_halfspaces']} half-spaces")
    return 0


#: name -> (one-line help, description, add_arguments, run); run returns the exit code
SUBCOMMANDS: dict[str, tuple[str, str, Callable[[argparse.ArgumentParser], None],
                             Callable[[argparse.Namespace], int]]] = {
    "run": ("run the controller node on a CAN bus (the 50 Hz loop)", node_run.DESCRIPTION,
            node_run.add_arguments, node_run.main),
    "prepare": ("build the offline design into a file that run --design loads",
                node_prepare.DESCRIPTION, node_prepare.add_arguments, node_prepare.main),
    "tube": ("print the offline tube design at one speed", TUBE_DESCRIPTION, _tube_arguments,
             _tube_run),
    "identify-actuator": ("fit the steering actuator's dead time and lag to bus frames",
                          identify_actuator.DESCRIPTION, identify_actuator.add_arguments,
                          identify_actuator.main),
    "identify-vehicle": ("fit the car's cornering stiffnesses and yaw inertia to bus frames",
                         identify_vehicle.DESCRIPTION, identify_vehicle.add_arguments,
                         identify_vehicle.main),
    "identify-pose-latency": ("fit the localisation's latency to bus frames",
                              identify_pose_latency.DESCRIPTION,
                              identify_pose_latency.add_arguments, identify_pose_latency.main),
    "identify-w": ("the residual box W of the tubesteer model from recordings",
                   identify_w.DESCRIPTION, identify_w.add_arguments, identify_w.main),
}


def build_parser() -> argparse.ArgumentParser:
    """The parser with one sub-parser per entry of :data:`SUBCOMMANDS`."""
    parser = argparse.ArgumentParser(prog="python -m controller", description=DESCRIPTION)
    parser.add_argument("--version", action="version",
                        version=f"tubesteer {package_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (help_text, description, add_arguments, run) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=description)
        add_arguments(p)
        p.set_defaults(run=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log_setup.configure()
    return int(args.run(args))


if __name__ == "__main__":
    sys.exit(main())
