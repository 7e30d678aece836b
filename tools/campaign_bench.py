"""Campaign benchmark (``python -m tools.campaign_bench``; ``make bench``). Not a test.

The same campaign, twice in one measurement: ``--runs`` lockstep runs (100 by default) of the
paper's 11 s scenario at 80 km/h, each with its own sensor seed, tubesteer robust, first on a
LocalCluster of one worker process, then of two. Reported: the wall time of each (the cluster's
start excluded, every run's import and design included), the speed-up, and the median time a
run takes on its worker against the scenario's 11 s (how many times real time a core runs).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from hil.campaign import connect, execute
from hil.campaign_spec import parse_spec, plan
from tools.qp_bench import machine

SPEC = """name = "campaign_bench"
base = "paper_80kph_mu06_nominal"
runs = {runs}
seed = 1
"""


def bench(runs: int, workers: tuple[int, ...] = (1, 2)) -> dict:
    spec = parse_spec(SPEC.format(runs=runs), "campaign_bench")
    cases = plan(spec)
    out: dict = {"runs": len(cases), "scenario": spec.base.name,
                 "scenario_s": spec.base.duration_s, "machine": machine(), "by_workers": {}}
    for n in workers:
        client, cluster, label = connect(n, None)
        try:
            client.wait_for_workers(n)
            rows: list[dict] = []
            t0 = time.perf_counter()
            execute(client, cases, rows.append)
            wall = time.perf_counter() - t0
        finally:
            client.close()
            cluster.close()
        failed = sum(r.get("status") != "ok" for r in rows)
        per_run = np.array([r["run_time_s"] for r in rows if r.get("status") == "ok"])
        out["by_workers"][str(n)] = {
            "cluster": label, "wall_s": wall, "failed": failed,
            "run_time_s_p50": float(np.median(per_run)) if per_run.size else None,
            "real_time_factor_per_core": (spec.base.duration_s / float(np.median(per_run))
                                          if per_run.size else None)}
        print(f"{len(cases)} runs on {label}: {wall:.1f} s ({failed} failed)", file=sys.stderr)
    if "1" in out["by_workers"] and "2" in out["by_workers"]:
        out["speedup_2_over_1"] = out["by_workers"]["1"]["wall_s"] / \
            out["by_workers"]["2"]["wall_s"]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=100, help="runs per measurement (100)")
    parser.add_argument("--json", default="bench/campaign.json", metavar="FILE",
                        help="where to write the result (default bench/campaign.json)")
    args = parser.parse_args(argv)
    if not 1 <= args.runs <= 10_000:
        print(f"error: --runs {args.runs}: want 1 <= RUNS <= 10000", file=sys.stderr)
        return 2
    result = bench(args.runs)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    one, two = result["by_workers"]["1"], result["by_workers"]["2"]
    print(f"{result['runs']} runs of {result['scenario']} ({result['scenario_s']:g} s): "
          f"1 worker {one['wall_s']:.1f} s, 2 workers {two['wall_s']:.1f} s, speed-up "
          f"{result['speedup_2_over_1']:.2f}x; a run {one['run_time_s_p50']:.2f} s on its worker "
          f"({one['real_time_factor_per_core']:.1f}x real time)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
