"""``python -m hil campaign``: Monte-Carlo and sweep studies of the controller on Dask.

    python -m hil campaign SPEC.toml --out DIR [--workers N | --scheduler ADDRESS]

The spec (TOML) names a base scenario, the profiles and controllers, the number of runs, a seed,
and what varies, by dotted key into the scenario's tables or the controller's config::

    name = "mu_mass_bank_80"
    base = "paper_80kph_mu06_nominal"     # a packaged name, or a file relative to the spec
    profiles = ["tubesteer", "paper"]     # default ["tubesteer"]
    controllers = ["robust", "conventional"]   # default ["robust"]
    runs = 200                            # random draws per grid point (default 1)
    seed = 7                              # default 0
    duration_s = 11.0                     # optional: the scenario's duration overridden
    config = "my_controller.toml"         # optional: a controller config, relative to the spec
    [vary]
    "road.friction" = { uniform = [0.5, 0.8] }
    "vehicle.mass_kg" = { uniform = [1100.0, 1500.0] }
    "road.bank_tan" = { choice = [0.0, 0.05, 0.1] }
    "initial.speed_kmh" = { normal = [80.0, 3.0] }
    "controller.lookahead.weights.input_weight" = { grid = [10.0, 30.0, 100.0] }

A key ``TABLE.KEY`` sets a key of the scenario's ``[path]``, ``[vehicle]``, ``[road]``,
``[actuator]``, ``[sensors]``, ``[initial]`` or ``[driver]`` table (the plant's; the
controller's model keeps its own belief), ``duration_s`` the duration; ``controller.SECTION.KEY``
sets a key of the controller config (controller/node/params.py), laid over the config file if
the spec names one, over each profile's defaults. The grids combine as a product; at every grid
point run ``i`` (0 .. runs-1) draws its uniform, normal and choice values and its sensor seed
(``sensors.seed``) from ``(seed, i)`` alone, so every grid point, profile and controller meets
the same cars, roads and noise, and adding runs keeps the runs made. A bad spec is refused with
one line naming the key (exit 2).

Each run (a grid point x a draw x a profile x a controller) is a lockstep run without a
recording on a Dask worker: a LocalCluster of one worker process per core (``--workers N``), or
the workers of a running scheduler (``--scheduler ADDRESS``). A run that raises is a row with
status ``failed`` and its error; a run lost with its worker is ``lost``. Each finished run is
appended to DIR/runs.jsonl as it comes back, keyed by a hash of everything that decides it (the
base scenario's text, the values, the seed, the controller config, the profile and the
controller): rerunning the spec into the same DIR skips the runs finished there (status ok or
failed) and retries the lost ones. At the end DIR/results.parquet holds one row per run and
DIR/report.md the distributions (hil/campaign_report.py).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
import tempfile
import time
import tomllib
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hil.campaign_spec import (
    SEED_KEY,
    CampaignSpec,
    Case,
    SpecError,
    case_setup,
    load_spec,
    packaged_campaigns,
    plan,
    scenario_values,
    with_config,
    with_profile,
)
from hil.scenario import (
    Scenario,
    scenario_from_dict,
    with_values,
)

DESCRIPTION = (
    "Run a Monte-Carlo or sweep study of the controller: the runs of SPEC.toml (a base scenario, "
    "profiles, controllers, what varies and how) lockstep on the workers of a Dask cluster, "
    "each judged as `hil run` judges it. Writes DIR/results.parquet (one row per run: the "
    "varied values, the seed, the metrics, the status), DIR/report.md (quantiles, worst cases, "
    "failures per profile and controller) and DIR/runs.jsonl (the runs as they finish: a "
    "rerun into DIR skips them). A bad spec or argument exits with status 2 and one line "
    "naming it.")
INSTALL_HINT = "pip install 'tubesteer[campaign]'"
MAX_WORKERS = 256
JOURNAL = "runs.jsonl"
RESULTS = "results.parquet"
REPORT = "report.md"
#: where --record keeps each run's recording: DIR/recordings/KEY/traffic.mcap
RECORDINGS = "recordings"
#: statuses a rerun skips (a run that raised raises again); "lost" runs are retried
FINISHED = ("ok", "failed")


# --- a run, on a worker ---------------------------------------------------------------------


@functools.cache
def _database():
    """The CAN database, loaded once per worker process."""
    from dbc.codec import load_database

    return load_database()


@functools.cache
def _designs() -> Any:
    """This worker's offline designs, built once per (configuration, speed point)."""
    from hil.harness import DesignMemo

    return DesignMemo()


def flat_metrics(metrics: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``metrics`` (hil.report.run_metrics) as scalar columns: nested tables by dotted name
    (``solve_time_s.p99``), strings, numbers, booleans and None as they are."""
    out: dict[str, Any] = {}
    for k, v in metrics.items():
        if isinstance(v, dict):
            out.update(flat_metrics(v, f"{prefix}{k}."))
        elif v is None or isinstance(v, str | bool | int | float):
            out[f"{prefix}{k}"] = v
    return out


def case_scenario(case: Case) -> Scenario:
    base = scenario_from_dict(tomllib.loads(case.scenario_text), source=case.scenario_source,
                              text=case.scenario_text)
    return with_values(base, {**scenario_values(case.values), SEED_KEY: case.seed})


def run_case(case: Case, record_dir: str | None = None) -> dict[str, Any]:
    """One run, lockstep, judged: the row of results.parquet. A run that raises is a row with
    status ``failed`` and the error (its type, message and where it was raised). With
    ``record_dir`` the run's recording is kept as ``record_dir/KEY/traffic.mcap`` (the row's
    ``recording``)."""
    from hil.harness import RunSpec, run_lockstep
    from hil.report import run_metrics

    t0 = time.perf_counter()
    row = case.identity()
    try:
        scenario = case_scenario(case)
        setup = case_setup(case.config, case.values, case.profile)
        db = _database()
        out = None if record_dir is None else Path(record_dir) / case.key
        data = run_lockstep(scenario, RunSpec(case.controller, None, None, case.profile), out,
                            setup=setup, db=db, designs=_designs())
        metrics = flat_metrics(run_metrics(data, db))
        row.update({"status": "ok", "error": None,
                    "recording": None if out is None else str(out / "traffic.mcap")})
        row.update({k: v for k, v in metrics.items() if k not in row})
    except Exception as exc:
        frame = traceback.extract_tb(exc.__traceback__)[-1:]
        where = f" (at {Path(frame[0].filename).name}:{frame[0].lineno})" if frame else ""
        message = " ".join(str(exc).split())[:500]
        row.update({"status": "failed", "error": f"{type(exc).__name__}: {message}{where}"})
    row["run_time_s"] = time.perf_counter() - t0
    return row


def lost_row(case: Case, error: BaseException | str) -> dict[str, Any]:
    """The row of a run that did not come back (its worker died, the task was cancelled)."""
    text = error if isinstance(error, str) else f"{type(error).__name__}: {error}"
    return {**case.identity(), "status": "lost", "error": " ".join(text.split())[:500]}


# --- the journal of finished runs -----------------------------------------------------------


def read_finished(out: Path) -> dict[str, dict[str, Any]]:
    """The rows DIR holds, by key: results.parquet's, then runs.jsonl's (the later win); a line
    cut short by a crash is skipped."""
    rows: dict[str, dict[str, Any]] = {}
    results = out / RESULTS
    if results.exists():
        import pyarrow.parquet as pq

        try:
            for row in pq.read_table(results).to_pylist():
                rows[row["key"]] = {k: v for k, v in row.items() if v is not None}
        except (OSError, ValueError, KeyError):
            pass  # a results file this command did not write: runs.jsonl is the record
    journal = out / JOURNAL
    if journal.exists():
        for line in journal.read_text(encoding="utf-8").splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(row, dict) and "key" in row:
                rows[row["key"]] = row
    return rows


class Journal:
    """DIR/runs.jsonl, appended one finished run a line, flushed at once."""

    def __init__(self, out: Path) -> None:
        self._file = (out / JOURNAL).open("a", encoding="utf-8")

    def write(self, row: dict[str, Any]) -> None:
        self._file.write(json.dumps(row, default=str) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()


# --- progress -------------------------------------------------------------------------------


def _duration(s: float) -> str:
    s = max(0, round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class Progress:
    """One line on stderr: done/total, the failures, the time so far and the ETA (from the pace
    of this session's runs); rewritten in place on a terminal, a line each 10 % elsewhere."""

    def __init__(self, total: int, skipped: int, stream: Any = None) -> None:
        self.total, self.skipped = total, skipped
        self.done = self.failed = 0
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self._shown = -1

    def line(self) -> str:
        elapsed = time.perf_counter() - self.t0
        todo = self.total - self.skipped
        eta = elapsed / self.done * (todo - self.done) if self.done else math.nan
        return (f"{self.skipped + self.done}/{self.total} runs"
                + (f" ({self.skipped} done before)" if self.skipped else "")
                + (f", {self.failed} failed" if self.failed else "")
                + f", {_duration(elapsed)} so far, ETA "
                + ("?" if math.isnan(eta) else _duration(eta)))

    def update(self, row: dict[str, Any] | None = None) -> None:
        if row is not None:
            self.done += 1
            self.failed += row.get("status") != "ok"
        todo = max(self.total - self.skipped, 1)
        if self.tty:
            self.stream.write(f"\r{self.line():<78}")
        elif (tenth := 10 * self.done // todo) != self._shown:
            self._shown = tenth
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


# --- execution on Dask ----------------------------------------------------------------------


def execute(client: Any, cases: list[Case], on_row: Callable[[dict[str, Any]], None],
            record_dir: Path | None = None) -> None:
    """Every case on ``client``'s workers, ``on_row`` called with each row as it comes back;
    with ``record_dir``, each run's recording kept there (:func:`run_case`)."""
    from distributed import as_completed

    if not cases:
        return
    record = None if record_dir is None else str(record_dir.resolve())
    futures = client.map(run_case, cases, [record] * len(cases), pure=False)
    case_of = {f.key: c for f, c in zip(futures, cases, strict=True)}
    for future in as_completed(futures):
        case = case_of[future.key]
        if future.status == "finished":
            row = future.result()
        else:  # the worker died with it, or the task was cancelled
            try:
                error: BaseException | str = future.exception() or future.status
            except BaseException as exc:  # a cancelled future raises its cancellation
                error = exc
            row = lost_row(case, error)
        future.release()
        on_row(row)


def workers_error(workers: int | None) -> str | None:
    """The command line's complaint about ``--workers`` (None: none given, or a good one)."""
    if workers is not None and not 1 <= workers <= MAX_WORKERS:
        return f"--workers {workers}: want an integer in [1, {MAX_WORKERS}]"
    return None


def default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def connect(workers: int | None, scheduler: str | None) -> tuple[Any, Any, str]:
    """A Client on a new LocalCluster of ``workers`` single-threaded worker processes (on the
    loopback), or on the running ``scheduler``; the cluster (None for a scheduler) and what it
    is, for the report."""
    import logging

    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="15s")
        except (OSError, TimeoutError) as exc:
            raise SpecError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
        n = len(client.scheduler_info(n_workers=-1).get("workers", {}))
        return client, None, f"the scheduler at {scheduler} ({n} workers when it started)"
    # the workers inherit this: one BLAS thread each (the matrices are small; see the Makefile)
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
        os.environ.setdefault(name, "1")
    n = workers or default_workers()
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           host="127.0.0.1", dashboard_address=None,
                           silence_logs=logging.ERROR)
    return Client(cluster), cluster, f"a LocalCluster of {n} worker process{'es' * (n > 1)}"


# --- the command ----------------------------------------------------------------------------


def _out_dir(text: str) -> Path:
    out = Path(text)
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as exc:
        raise SpecError(f"--out {text}: cannot write there: {exc.strerror or exc}") from None
    return out


def _require_dask() -> str | None:
    """None when dask.distributed and pyarrow import, else the line that says how to get them."""
    try:
        import distributed  # noqa: F401
        import pyarrow  # noqa: F401
    except ImportError as exc:
        return (f"error: python -m hil campaign needs dask.distributed and pyarrow ({exc.name} "
                f"is missing): {INSTALL_HINT}")
    return None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", metavar="SPEC.toml", help="the campaign (hil/campaign.py says "
                        "what it holds; docs/campaigns.md shows examples), or the name of a "
                        "packaged one (hil/campaigns: "
                        f"{', '.join(packaged_campaigns())})")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output directory; a rerun into it skips the runs finished there")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="worker processes of the LocalCluster (default: one per core)")
    parser.add_argument("--record", action="store_true",
                        help="keep each run's recording as DIR/recordings/KEY/traffic.mcap "
                             "(for identify-w; the workers must see DIR)")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="run on the workers of a running Dask scheduler "
                             "(tcp://HOST:8786) instead of a LocalCluster")
    parser.add_argument("--profile", default=None, metavar="PROFILE",
                        help="run only this profile of the spec's (tubesteer or paper)")
    parser.add_argument("--config", default=None, metavar="FILE.toml",
                        help="a controller config laid over the spec's own (its keys win), "
                             "as hil run and hil paper take one; checked against every "
                             "profile the campaign runs")


def pending(spec: CampaignSpec, out: Path) -> tuple[list[Case], dict[str, dict[str, Any]]]:
    """The campaign's runs, in plan order, and the rows of those DIR has finished, by key."""
    cases = plan(spec)
    keys = {c.key for c in cases}
    finished = {k: r for k, r in read_finished(out).items()
                if k in keys and r.get("status") in FINISHED}
    return cases, finished


def run_campaign(spec: CampaignSpec, out: Path, client: Any, cluster_label: str,
                 stream: Any = None, record: bool = False) -> list[dict[str, Any]]:
    """Run the campaign's runs that DIR has not finished on ``client`` (None: there must be
    none), write results.parquet and report.md; the rows, in plan order. Interrupted (Ctrl-C),
    it still writes what finished."""
    from hil.campaign_figures import campaign_figures
    from hil.campaign_report import campaign_report, write_results

    cases, rows = pending(spec, out)
    todo = [c for c in cases if c.key not in rows]
    (out / "spec.toml").write_text(spec.text, encoding="utf-8")
    progress = Progress(len(cases), len(cases) - len(todo), stream)
    progress.update()
    journal = Journal(out)

    def on_row(row: dict[str, Any]) -> None:
        rows[row["key"]] = row
        journal.write(row)
        progress.update(row)

    t0 = time.perf_counter()
    try:
        execute(client, todo, on_row, out / RECORDINGS if record else None)
    finally:
        journal.close()
        progress.close()
        ordered = [rows[c.key] for c in cases if c.key in rows]
        write_results(ordered, out / RESULTS, tuple(v.key for v in spec.vary))
        figures = campaign_figures(spec, ordered, out)
        report = campaign_report(spec, ordered, len(cases), time.perf_counter() - t0,
                                 len(todo), cluster_label, [p.relative_to(out) for p in figures])
        (out / REPORT).write_text(report, encoding="utf-8")
    return ordered


def main(args: argparse.Namespace) -> int:
    """``python -m hil campaign``: 0 once every run has a row (failed ones too), 2 for a bad
    spec or argument, 130 when interrupted."""
    try:
        if (problem := workers_error(args.workers)) is not None:
            raise SpecError(problem)
        if args.workers is not None and args.scheduler is not None:
            raise SpecError("--workers: not with --scheduler (its cluster has its workers)")
        spec = load_spec(args.spec)
        if args.profile is not None:
            spec = with_profile(spec, args.profile)
        if args.config is not None:
            spec = with_config(spec, args.config)
        out = _out_dir(args.out)
    except SpecError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    missing = _require_dask()
    if missing:
        print(missing, file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    cases, finished = pending(spec, out)
    client = cluster = None
    label = "no cluster (every run was done before)"
    if len(finished) < len(cases):
        try:
            client, cluster, label = connect(args.workers, args.scheduler)
        except SpecError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    try:
        rows = run_campaign(spec, out, client, label, record=args.record)
    except KeyboardInterrupt:
        print(f"interrupted: the finished runs are in {out / RESULTS}; rerun to go on",
              file=sys.stderr)
        return 130
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    failed = sum(r.get("status") != "ok" for r in rows)
    print(f"{spec.name}: {len(rows)} runs ({failed} not ok) in "
          f"{time.perf_counter() - t0:.1f} s on {label}; wrote {out / RESULTS}, {out / REPORT}")
    return 0
