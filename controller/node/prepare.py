"""``python -m controller prepare``: the node's offline design, built once into a design file.

    python -m controller prepare --out design.npz [--config FILE.toml] [--profile P]
                                 [--tube KIND] [--speeds LOW:HIGH]

builds every scheduled speed point (or those of ``--speeds``) of the configuration's MPC, on any
computer, and writes them with :mod:`controller.law.design_cache`. ``controller run --design
design.npz`` then loads them instead of building them (the paper profile's sets take about half
a second per speed point; a design file makes its start as quick as the tubesteer profile's).
The file carries a key of the configuration and the software version: ``run`` refuses a file
made from another one.
"""

from __future__ import annotations

import argparse
import sys
import time

from controller.law.design_cache import DesignCacheError, save_designs
from controller.node.identity import design_key
from controller.node.params import ControllerParams, ParamsError
from controller.node.profile_law import steering_law
from controller.node.run import add_config_arguments, config_from_arguments, speed_points

#: what ``python -m controller prepare --help`` says the command does
DESCRIPTION = (
    "Build the controller's offline design (the MPC at every scheduled speed, or at --speeds) "
    "and write it to a design file that `controller run --design FILE` loads instead of "
    "building it. The file is bound to the configuration and the software version it was "
    "built with; run refuses another.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--out`` and the configuration's options (those of ``controller run``)."""
    parser.add_argument("--out", required=True, metavar="FILE.npz",
                        help="the design file to write")
    add_config_arguments(parser)


def build(setup: ControllerParams, speeds_mps: list[float] | None) -> dict:
    """The law's designs at ``speeds_mps`` (default: the whole grid) for ``setup``."""
    law = steering_law(setup)
    law.prepare(speeds_mps)
    return law.designs


def main(args: argparse.Namespace) -> int:
    try:
        setup = config_from_arguments(args)
        speeds = speed_points(args.speeds, None)
        t0 = time.perf_counter()
        designs = build(setup, speeds)
        save_designs(args.out, designs, design_key(setup))
    except (ValueError, ParamsError, OSError, DesignCacheError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {len(designs)} speed points of the {setup.profile} profile to {args.out} "
          f"in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0
