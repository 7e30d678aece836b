"""Instructions per latency window, counted by callgrind (``make bench``; not a test).

The loop benchmark (:mod:`tools.loop_bench`) times the window from the frame that
completes a cycle's inputs to the command on the bus; on a shared VM those times move by a
factor of two from one minute to the next. The number of instructions the window executes
does not: valgrind's callgrind counts them, the same for the same code whatever else the host
is doing. This is the measure to compare two versions of the code by.

The node core of the loop benchmark (its straight path, engaged at 20 m/s, the same car
frames) runs without threads on a ``virtual`` bus: ``--warm-up`` cycles, then ``--windows``
cycles whose window (``on_frame`` of the PoseHeading, ``step``, the command handed to the
bus) runs inside ``itertools.starmap``. Callgrind collects only inside ``starmap_next``, so
it counts those windows alone, nothing the node, numpy, filterpy, DAQP, cantools or python-can
do outside them (a node module that itself used ``itertools.starmap`` would be counted outside
the windows too). ``--piece module:attr`` counts only what is spent inside one function
within the windows, e.g. ``controller.law.mpc:TubeMpc.solve``.

    python -m tools.window_count [--windows N] [--warm-up N] [--piece M:ATTR]
                                      [--json FILE]

Needs ``valgrind`` on the PATH and takes about a minute and a half.
"""

from __future__ import annotations

import argparse
import importlib
import itertools
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

#: set in the environment of the run under valgrind
_INNER = "TUBESTEER_WINDOW_COUNT_INNER"
_PERIOD_S = 0.02
_SPEED_MPS = 20.0


def _wrap_piece(piece: str, counting: list[bool]) -> Callable[[], None]:
    """Make ``module:Class.attr`` run inside starmap while ``counting[0]`` is set; returns
    what puts the original back."""
    module_name, _, attr = piece.partition(":")
    owner: object = importlib.import_module(module_name)
    *path, name = attr.split(".")
    for part in path:
        owner = getattr(owner, part)
    original = getattr(owner, name)

    def counted(*args: object, **kwargs: object) -> object:
        if counting[0]:
            return next(itertools.starmap(lambda: original(*args, **kwargs), [()]))
        return original(*args, **kwargs)

    setattr(owner, name, counted)
    return lambda: setattr(owner, name, original)


def _inner(windows: int, warm_up: int, piece: str | None) -> None:
    """The run under valgrind: warm up, then the counted windows (of one piece, if given)."""
    counting = [False]
    restore = _wrap_piece(piece, counting) if piece else None
    try:
        _run_windows(windows, warm_up, counting, piece is None)
    finally:
        if restore is not None:
            restore()


def _run_windows(windows: int, warm_up: int, counting: list[bool], whole: bool) -> None:
    # imported here: the outer process only starts valgrind and reads its report
    import gc
    import uuid

    import can

    from controller.node.core import ControllerCore
    from controller.node.params import profile_defaults
    from dbc.codec import Sender, load_database
    from tools.loop_bench import bench_path, car_frames, driver_cycle

    # the paper profile, as bench/window_instructions.json records it
    core = ControllerCore(bench_path(), profile_defaults("paper"))
    core.prepare([_SPEED_MPS])
    tx = Sender(load_database())
    channel = f"window-count-{uuid.uuid4().hex}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    car_bus = can.Bus(interface="virtual", channel=channel)

    def window(frame: can.Message, now_s: float) -> None:
        core.on_frame(frame, now_s)
        for msg in core.step(now_s):
            node_bus.send(msg)

    def in_starmap(frame: can.Message, now_s: float) -> None:
        next(itertools.starmap(window, [(frame, now_s)]))

    counted = in_starmap if whole else window

    gc.collect()
    gc.freeze()
    automatic = gc.isenabled()
    gc.disable()  # as in the loop: no collection inside a window
    try:
        for k in range(warm_up + windows):
            now = k * _PERIOD_S
            frames = car_frames(tx, now, _SPEED_MPS, driver_cycle(k, _PERIOD_S))
            for frame in frames[:-1]:
                core.on_frame(frame, now)
            measured = k >= warm_up
            counting[0] = measured
            (counted if measured else window)(frames[-1], now)
            counting[0] = False
            core.mark_sent(now)
            for msg in core.finish(now):
                node_bus.send(msg)
            while car_bus.recv(0.0) is not None:
                pass
    finally:
        node_bus.shutdown()
        car_bus.shutdown()
        gc.unfreeze()
        if automatic:
            gc.enable()
    if core.mode.mode.name != "ACTIVE":
        raise SystemExit(f"window_count: the node ended in {core.mode.mode.name}, not ACTIVE")


def count(windows: int = 100, warm_up: int = 200, piece: str | None = None) -> dict:
    """Run the windows under callgrind; returns the counts (raises RuntimeError on failure)."""
    valgrind = shutil.which("valgrind")
    if valgrind is None:
        raise RuntimeError("window_count needs valgrind on the PATH (apt install valgrind)")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "callgrind.out"
        cmd = [valgrind, "--tool=callgrind", "--collect-atstart=no",
               "--toggle-collect=starmap_next", f"--callgrind-out-file={out}",
               sys.executable, "-m", "tools.window_count", "--windows", str(windows),
               "--warm-up", str(warm_up)] + (["--piece", piece] if piece else [])
        env = {**os.environ, _INNER: "1", "OPENBLAS_NUM_THREADS": "1"}
        run = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        found = re.search(r"Collected\s*:\s*(\d+)", run.stderr)
        if run.returncode != 0 or found is None:
            raise RuntimeError(f"window_count: the run under valgrind failed "
                               f"(exit {run.returncode}):\n{run.stderr[-2000:]}")
    total = int(found.group(1))
    return {"windows": windows, "warm_up": warm_up, "piece": piece,
            "instructions_total": total, "instructions_per_window": round(total / windows)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.window_count",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--windows", type=int, default=100, help="windows counted")
    parser.add_argument("--warm-up", type=int, default=200, help="cycles run before them")
    parser.add_argument("--piece", default=None, metavar="MODULE:ATTR",
                        help="count only inside this function, "
                             "e.g. controller.law.mpc:TubeMpc.solve")
    parser.add_argument("--json", default="bench/window_instructions.json",
                        help="where to write the result")
    args = parser.parse_args(argv)
    if args.windows < 1 or args.warm_up < 0:
        parser.error("--windows must be >= 1 and --warm-up >= 0")
    if os.environ.get(_INNER):
        _inner(args.windows, args.warm_up, args.piece)
        return 0
    try:
        result = count(args.windows, args.warm_up, args.piece)
    except RuntimeError as exc:
        print(exc, file=sys.stderr)
        return 1
    result["machine"] = (f"{platform.node()} {platform.machine()} Python "
                         f"{platform.python_version()}")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    what = f"inside {args.piece}" if args.piece else "per latency window"
    print(f"{result['instructions_per_window']:,} instructions {what} "
          f"({args.windows} windows after {args.warm_up} cycles); wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
