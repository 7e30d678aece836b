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
import hashlib
import itertools
import json
import math
import os
import sys
import tempfile
import time
import tomllib
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from controller.law.mpc_config import PROFILES
from controller.node.params import ControllerParams, ParamsError, parse_params
from hil.scenario import (
    PLANT_TABLES,
    VALUE_KEYS,
    Scenario,
    ScenarioError,
    load_scenario,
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
CONTROLLERS = ("robust", "conventional")
DISTRIBUTIONS = ("uniform", "normal", "choice", "grid")
SPEC_KEYS = {"name", "base", "profiles", "controllers", "runs", "seed", "duration_s", "config",
             "vary"}
#: the prefix of a varied key of the controller config
CONTROLLER_PREFIX = "controller."
#: the varied keys the campaign sets itself
SEED_KEY = "sensors.seed"
MAX_RUNS = 100_000
MAX_ROWS = 1_000_000
MAX_WORKERS = 256
#: the longest duration_s [s], as ``hil run --duration``'s (a run keeps its cycles in memory)
MAX_DURATION_S = 3600.0
#: the journal of finished runs in DIR, one JSON object a line
JOURNAL = "runs.jsonl"
RESULTS = "results.parquet"
REPORT = "report.md"
#: statuses a rerun skips (a run that raised raises again); "lost" runs are retried
FINISHED = ("ok", "failed")


class SpecError(ValueError):
    """A campaign spec or argument that cannot be used; the message names the key."""


@dataclass(frozen=True)
class Vary:
    """One varied key: ``kind`` one of :data:`DISTRIBUTIONS` and its ``values`` (uniform: low,
    high; normal: mean, standard deviation; choice and grid: the values)."""

    key: str
    kind: str
    values: tuple[Any, ...]

    @property
    def random(self) -> bool:
        return self.kind != "grid"

    def draw(self, rng: np.random.Generator) -> Any:
        if self.kind == "uniform":
            return float(rng.uniform(self.values[0], self.values[1]))
        if self.kind == "normal":
            return float(rng.normal(self.values[0], self.values[1]))
        return self.values[int(rng.integers(len(self.values)))]

    def checked_values(self) -> tuple[Any, ...]:
        """The values checked against the scenario or the config before anything runs: a range's
        ends, a normal's mean, every value of a choice or a grid."""
        return self.values[:1] if self.kind == "normal" else self.values

    def describe(self) -> str:
        if self.kind == "uniform":
            return f"uniform on [{self.values[0]:g}, {self.values[1]:g}]"
        if self.kind == "normal":
            return f"normal, mean {self.values[0]:g}, sd {self.values[1]:g}"
        return f"{self.kind} of {', '.join(_fmt_value(v) for v in self.values)}"


def _fmt_value(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


@dataclass(frozen=True)
class CampaignSpec:
    name: str
    base: Scenario
    profiles: tuple[str, ...]
    controllers: tuple[str, ...]
    runs: int
    seed: int
    duration_s: float | None
    config: dict[str, Any]
    vary: tuple[Vary, ...]
    source: str
    text: str

    @property
    def grids(self) -> tuple[Vary, ...]:
        return tuple(v for v in self.vary if not v.random)

    @property
    def draws(self) -> tuple[Vary, ...]:
        return tuple(v for v in self.vary if v.random)

    @property
    def grid_points(self) -> int:
        return math.prod(len(g.values) for g in self.grids)

    @property
    def rows(self) -> int:
        return self.runs * self.grid_points * len(self.profiles) * len(self.controllers)


@dataclass(frozen=True)
class Case:
    """One run of a campaign, all a worker needs: picklable, and the same on any machine."""

    key: str
    run: int
    grid: int
    profile: str
    controller: str
    seed: int
    #: the varied values by dotted key, scenario's and controller config's
    values: dict[str, Any]
    scenario_text: str
    scenario_source: str
    config: dict[str, Any]

    def identity(self) -> dict[str, Any]:
        """The row's own columns, before the metrics."""
        return {"key": self.key, "run": self.run, "grid": self.grid, "profile": self.profile,
                "controller": self.controller, "seed": self.seed, **self.values}


# --- the spec -------------------------------------------------------------------------------


def _where(key: str) -> str:
    return f'vary."{key}"'


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _finite_pair(key: str, kind: str, raw: object, what: str) -> tuple[float, float]:
    if not (isinstance(raw, list) and len(raw) == 2 and all(_is_number(v) for v in raw)
            and all(math.isfinite(v) for v in raw)):
        raise SpecError(f"{_where(key)}: {kind} wants [{what}], two finite numbers, got {raw!r}")
    return float(raw[0]), float(raw[1])


def _scalars(key: str, kind: str, raw: object) -> tuple[Any, ...]:
    """The values of a choice or a grid: a non-empty list of numbers (ints and floats read as
    floats when mixed), strings or booleans, all of one kind."""
    if not isinstance(raw, list) or not raw:
        raise SpecError(f"{_where(key)}: {kind} wants a non-empty list of values, got {raw!r}")
    kinds = {"number" if _is_number(v) else type(v).__name__ for v in raw}
    if not kinds <= {"number", "str", "bool"} or len(kinds) > 1:
        raise SpecError(f"{_where(key)}: {kind} wants values of one kind (numbers, strings or "
                        f"booleans), got {raw!r}")
    if kinds == {"number"}:
        if not all(math.isfinite(v) for v in raw):
            raise SpecError(f"{_where(key)}: {kind} values must be finite, got {raw!r}")
        if any(isinstance(v, float) for v in raw):
            raw = [float(v) for v in raw]
    if len(set(raw)) != len(raw):
        raise SpecError(f"{_where(key)}: {kind} values repeat, got {raw!r}")
    return tuple(raw)


def parse_vary(key: str, table: dict[str, Any]) -> Vary:
    """One ``[vary]`` entry, or a SpecError naming its key."""
    kinds = [k for k in table if k in DISTRIBUTIONS]
    if len(kinds) != 1 or len(table) != 1:
        raise SpecError(f"{_where(key)}: want one of {', '.join(DISTRIBUTIONS)} "
                        f"(e.g. {{ uniform = [0.5, 0.8] }}), got {table!r}")
    kind = kinds[0]
    raw = table[kind]
    if kind == "uniform":
        lo, hi = _finite_pair(key, kind, raw, "low, high")
        if not lo < hi:
            raise SpecError(f"{_where(key)}: uniform wants low < high, got {raw!r}")
        return Vary(key, kind, (lo, hi))
    if kind == "normal":
        mean, sd = _finite_pair(key, kind, raw, "mean, standard deviation")
        if not sd > 0.0:
            raise SpecError(f"{_where(key)}: normal wants a standard deviation > 0, got {raw!r}")
        return Vary(key, kind, (mean, sd))
    return Vary(key, kind, _scalars(key, kind, raw))


def _flat_vary(table: dict[str, Any], prefix: str = "") -> Iterable[tuple[str, dict]]:
    """``[vary]``'s entries by dotted key: a quoted key ("road.friction") and TOML's nested
    tables (road.friction unquoted) alike."""
    for k, v in table.items():
        key = f"{prefix}{k}"
        if not isinstance(v, dict):
            raise SpecError(f"{_where(key)}: want a table like {{ uniform = [low, high] }}, "
                            f"got {v!r}")
        if v and not set(v) & set(DISTRIBUTIONS) and all(isinstance(x, dict)
                                                         for x in v.values()):
            yield from _flat_vary(v, f"{key}.")
        else:
            yield key, v


def _nested(dotted: str, value: Any) -> dict[str, Any]:
    out: Any = value
    for part in reversed(dotted.split(".")):
        out = {part: out}
    return out


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` laid over ``base``, table by table."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def controller_overrides(values: dict[str, Any]) -> dict[str, Any]:
    """The controller config's tables that ``values``' ``controller.*`` keys set."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if key.startswith(CONTROLLER_PREFIX):
            out = _merge(out, _nested(key[len(CONTROLLER_PREFIX):], value))
    return out


def scenario_values(values: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in values.items() if not k.startswith(CONTROLLER_PREFIX)}


def case_setup(config: dict[str, Any], values: dict[str, Any],
               profile: str) -> ControllerParams | None:
    """The controller's parameters: the config file's tables and the varied ``controller.*``
    keys laid over ``profile``'s defaults; None (the defaults) when neither sets anything."""
    doc = _merge(config, controller_overrides(values))
    if not doc:
        return None
    return parse_params(tomli_w.dumps(doc), "the controller config", profile=profile)


def _check_vary(v: Vary, base: Scenario, config: dict[str, Any],
                profiles: tuple[str, ...]) -> None:
    """Each value :meth:`Vary.checked_values` gives, set alone, is one the scenario or the
    controller config takes, else a SpecError naming the key."""
    if v.key == SEED_KEY:
        raise SpecError(f"{_where(v.key)}: each run's sensor seed comes from the spec's seed")
    if v.key.startswith(CONTROLLER_PREFIX):
        if v.key.count(".") < 2:
            raise SpecError(f"{_where(v.key)}: want controller.SECTION.KEY (a key of the "
                            "controller config, controller/node/params.py)")
        for value, profile in itertools.product(v.checked_values(), profiles):
            try:
                case_setup(config, {v.key: value}, profile)
            except ParamsError as exc:
                raise SpecError(f"{_where(v.key)} = {_fmt_value(value)} ({profile} profile): "
                                f"{exc}") from None
        return
    table, _, rest = v.key.partition(".")
    if v.key not in VALUE_KEYS and (table not in PLANT_TABLES | {"path"} or not rest):
        tables = ", ".join(sorted(PLANT_TABLES | {"path"}))
        raise SpecError(f"{_where(v.key)}: not a key of the scenario (TABLE.KEY, TABLE one of "
                        f"{tables}; or {', '.join(sorted(VALUE_KEYS))}) or of the controller "
                        "config (controller.SECTION.KEY)")
    for value in v.checked_values():
        try:
            with_values(base, {v.key: value})
        except ScenarioError as exc:
            raise SpecError(f"{_where(v.key)} = {_fmt_value(value)}: {exc}") from None


def _names(doc: dict, key: str, allowed: tuple[str, ...], default: tuple[str, ...]
           ) -> tuple[str, ...]:
    raw = doc.get(key, list(default))
    if (not isinstance(raw, list) or not raw or any(v not in allowed for v in raw)
            or len(set(raw)) != len(raw)):
        raise SpecError(f"{key}: want a list of distinct names out of {', '.join(allowed)}, "
                        f"got {raw!r}")
    return tuple(raw)


def _integer(doc: dict, key: str, default: int, lo: int, hi: int) -> int:
    raw = doc.get(key, default)
    if isinstance(raw, bool) or not isinstance(raw, int) or not lo <= raw <= hi:
        raise SpecError(f"{key}: want an integer in [{lo}, {hi}], got {raw!r}")
    return raw


def _base(raw: object, spec_dir: Path) -> Scenario:
    if not isinstance(raw, str) or not raw:
        raise SpecError(f"base: want a packaged scenario name or a scenario file, got {raw!r}")
    local = spec_dir / raw
    try:
        return load_scenario(str(local) if local.is_file() else raw)
    except ScenarioError as exc:
        raise SpecError(f"base: {exc}") from None


def _config(raw: object, spec_dir: Path, profiles: tuple[str, ...]) -> dict[str, Any]:
    if raw is None:
        return {}
    if not isinstance(raw, str) or not raw:
        raise SpecError(f"config: want a controller config file, got {raw!r}")
    path = spec_dir / raw
    try:
        text = path.read_text(encoding="utf-8")
        for profile in profiles:
            parse_params(text, str(path), profile=profile)
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(f"config: {path}: cannot read: {exc}") from None
    except ParamsError as exc:
        raise SpecError(f"config: {exc}") from None
    return tomllib.loads(text)


def parse_spec(text: str, source: str = "<spec>", spec_dir: Path | None = None) -> CampaignSpec:
    """The campaign of a spec's TOML ``text`` (files it names relative to ``spec_dir``), every
    key checked, or a SpecError naming the first bad one."""
    spec_dir = spec_dir if spec_dir is not None else Path(".")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"not valid TOML: {exc}") from None
    unknown = sorted(set(doc) - SPEC_KEYS)
    if unknown:
        raise SpecError(f"{unknown[0]}: unknown key (known: {', '.join(sorted(SPEC_KEYS))})")
    name = doc.get("name", Path(source).stem)
    if not isinstance(name, str) or not name:
        raise SpecError(f"name: want a non-empty string, got {name!r}")
    if "base" not in doc:
        raise SpecError("base: required (a packaged scenario name or a scenario file)")
    base = _base(doc["base"], spec_dir)
    profiles = _names(doc, "profiles", PROFILES, ("tubesteer",))
    controllers = _names(doc, "controllers", CONTROLLERS, ("robust",))
    runs = _integer(doc, "runs", 1, 1, MAX_RUNS)
    seed = _integer(doc, "seed", 0, 0, 2**32 - 1)
    duration = doc.get("duration_s")
    if duration is not None:
        if not (_is_number(duration) and 0 < duration <= MAX_DURATION_S):
            raise SpecError(f"duration_s: want a number of seconds, 0 < S <= "
                            f"{MAX_DURATION_S:g}, got {duration!r}")
        duration = float(duration)
        try:
            base = with_values(base, {"duration_s": duration})
        except ScenarioError as exc:
            raise SpecError(f"duration_s: {exc}") from None
    config = _config(doc.get("config"), spec_dir, profiles)
    table = doc.get("vary", {})
    if not isinstance(table, dict):
        raise SpecError(f"vary: want a table of KEY = {{ DISTRIBUTION = ... }}, got {table!r}")
    vary = tuple(parse_vary(key, entry) for key, entry in _flat_vary(table))
    for v in vary:
        _check_vary(v, base, config, profiles)
    spec = CampaignSpec(name, base, profiles, controllers, runs, seed, duration, config, vary,
                        source, text)
    if spec.rows > MAX_ROWS:
        raise SpecError(f"runs: {runs} runs x {spec.grid_points} grid points x "
                        f"{len(profiles)} profiles x {len(controllers)} controllers make "
                        f"{spec.rows} runs, more than {MAX_ROWS}")
    return spec


def load_spec(path: str | Path) -> CampaignSpec:
    """:func:`parse_spec` of a file; the SpecError's message starts with the file's name."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(f"{p}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        return parse_spec(text, str(p), p.parent)
    except SpecError as exc:
        raise SpecError(f"{p}: {exc}") from None


# --- the plan -------------------------------------------------------------------------------


def run_draws(spec: CampaignSpec, run: int) -> tuple[int, dict[str, Any]]:
    """Run ``run``'s sensor seed and random values, from ``(spec.seed, run)`` alone."""
    rng = np.random.default_rng([spec.seed, run])
    seed = int(rng.integers(0, 2**31))
    return seed, {v.key: v.draw(rng) for v in spec.draws}


def case_key(scenario: dict[str, Any], values: dict[str, Any], config: dict[str, Any], profile: str,
             controller: str) -> str:
    """The hash of everything that decides a run, the same on any machine and in any session:
    the scenario's TOML as parsed (not its comments, which name its file), the values, the
    controller config, the profile and the controller."""
    doc = {"scenario": scenario, "values": values, "config": config,
           "profile": profile, "controller": controller}
    blob = json.dumps(doc, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def plan(spec: CampaignSpec) -> list[Case]:
    """Every run of the campaign: run by run, grid point by grid point, then profile and
    controller."""
    grid_keys = [g.key for g in spec.grids]
    points = list(itertools.product(*(g.values for g in spec.grids)))
    scenario = tomllib.loads(spec.base.text)
    cases = []
    for run in range(spec.runs):
        seed, drawn = run_draws(spec, run)
        for g, point in enumerate(points):
            values = {**dict(zip(grid_keys, point, strict=True)), **drawn}
            values = {v.key: values[v.key] for v in spec.vary}  # the spec's order
            keyed = {**values, SEED_KEY: seed}
            for profile, controller in itertools.product(spec.profiles, spec.controllers):
                key = case_key(scenario, keyed, spec.config, profile, controller)
                cases.append(Case(key, run, g, profile, controller, seed, values,
                                  spec.base.text, spec.base.source, spec.config))
    return cases


# --- a run, on a worker ---------------------------------------------------------------------


@functools.cache
def _database():
    """The CAN database, loaded once per worker process."""
    from dbc.codec import load_database

    return load_database()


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


def run_case(case: Case) -> dict[str, Any]:
    """One run, lockstep, judged: the row of results.parquet. A run that raises is a row with
    status ``failed`` and the error (its type, message and where it was raised)."""
    from hil.harness import RunSpec, run_lockstep
    from hil.report import run_metrics

    t0 = time.perf_counter()
    row = case.identity()
    try:
        scenario = case_scenario(case)
        setup = case_setup(case.config, case.values, case.profile)
        db = _database()
        data = run_lockstep(scenario, RunSpec(case.controller, None, None, case.profile), None,
                            setup=setup, db=db)
        metrics = flat_metrics(run_metrics(data, db))
        row.update({"status": "ok", "error": None})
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


def execute(client: Any, cases: list[Case], on_row: Callable[[dict[str, Any]], None]) -> None:
    """Every case on ``client``'s workers, ``on_row`` called with each row as it comes back."""
    from distributed import as_completed

    if not cases:
        return
    futures = client.map(run_case, cases, pure=False)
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
                        "what it holds; docs/campaigns.md shows examples)")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output directory; a rerun into it skips the runs finished there")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="worker processes of the LocalCluster (default: one per core)")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="run on the workers of a running Dask scheduler "
                             "(tcp://HOST:8786) instead of a LocalCluster")


def pending(spec: CampaignSpec, out: Path) -> tuple[list[Case], dict[str, dict[str, Any]]]:
    """The campaign's runs, in plan order, and the rows of those DIR has finished, by key."""
    cases = plan(spec)
    keys = {c.key for c in cases}
    finished = {k: r for k, r in read_finished(out).items()
                if k in keys and r.get("status") in FINISHED}
    return cases, finished


def run_campaign(spec: CampaignSpec, out: Path, client: Any, cluster_label: str,
                 stream: Any = None) -> list[dict[str, Any]]:
    """Run the campaign's runs that DIR has not finished on ``client`` (None: there must be
    none), write results.parquet and report.md; the rows, in plan order. Interrupted (Ctrl-C),
    it still writes what finished."""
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
        execute(client, todo, on_row)
    finally:
        journal.close()
        progress.close()
        ordered = [rows[c.key] for c in cases if c.key in rows]
        write_results(ordered, out / RESULTS, tuple(v.key for v in spec.vary))
        report = campaign_report(spec, ordered, len(cases), time.perf_counter() - t0,
                                 len(todo), cluster_label)
        (out / REPORT).write_text(report, encoding="utf-8")
    return ordered


def main(args: argparse.Namespace) -> int:
    """``python -m hil campaign``: 0 once every run has a row (failed ones too), 2 for a bad
    spec or argument, 130 when interrupted."""
    try:
        if args.workers is not None and not 1 <= args.workers <= MAX_WORKERS:
            raise SpecError(f"--workers {args.workers}: want an integer in [1, {MAX_WORKERS}]")
        if args.workers is not None and args.scheduler is not None:
            raise SpecError("--workers: not with --scheduler (its cluster has its workers)")
        spec = load_spec(args.spec)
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
        rows = run_campaign(spec, out, client, label)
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
