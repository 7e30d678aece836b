"""What the study tools share (``tools.cars_unlike_the_belief``,
``tools.recorded_path_study``, ``tools.sensor_study``, ``tools.vehicle_identification_study``):
the command line's ``--output`` and ``--workers``, the runs spread over processes, and the rows
written as JSON beside the markdown table printed."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path


def study_parser(prog: str, doc: str, default_output: str, *,
                 workers: bool = True) -> argparse.ArgumentParser:
    """A parser with ``--output FILE.json`` (default ``default_output``) and, if ``workers``,
    ``--workers N``; its description the first paragraph of ``doc``."""
    parser = argparse.ArgumentParser(prog=prog, description=doc.split("\n\n")[0])
    parser.add_argument("--output", default=default_output, metavar="FILE.json",
                        help="where to write the rows (default: %(default)s)")
    if workers:
        parser.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                            help="processes (default: one per core)")
    return parser


def check_workers(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Exit 2 naming ``--workers`` if it is below 1."""
    if args.workers < 1:
        parser.error("argument --workers: must be at least 1")


def run_parallel(run: Callable[..., dict], jobs: Sequence[tuple], workers: int) -> list[dict]:
    """``run(*job)`` for every job, on ``workers`` processes, in the jobs' order."""
    with ProcessPoolExecutor(workers) as pool:
        rows = list(pool.map(run, *zip(*jobs, strict=True)))
    print(f"{len(rows)} runs", file=sys.stderr)
    return rows


def write_rows(rows: list[dict], output: str, table: Callable[[list[dict]], str]) -> int:
    """Write ``rows`` as JSON to ``output`` and print ``table(rows)``; 0, the exit status."""
    Path(output).parent.mkdir(parents=True, exist_ok=True)
    Path(output).write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    print(table(rows))
    return 0
