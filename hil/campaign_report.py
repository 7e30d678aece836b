"""A campaign's results: ``results.parquet`` (one row per run) and ``report.md``.

The report groups the runs by profile and controller (and by grid point, when the spec has
grids) and gives, over the runs that finished, the quantiles of max |e_y| and of the time above
0.4 g, the share of runs over the 0.1 s budget of that time, the runs that broke the steering
limits or left the road, the worst run with its parameters, and the failures.
"""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from hil.campaign_spec import CampaignSpec

#: the columns every row has, in front of the varied values and the metrics
IDENTITY = ("key", "run", "grid", "profile", "controller", "seed")
STATUS = ("status", "error", "run_time_s")
#: the string columns, typed even when every value is null (no run failed)
STRINGS = ("key", "profile", "controller", "status", "error")
QUANTILES = (50, 90, 99)
#: a run spends at most this long above 0.4 g [s] (the robustness criterion of issue 14)
TIME_ABOVE_BUDGET_S = 0.1
#: (column, label, digits) of the distributions in the report
DISTRIBUTED = (("max_abs_e_y_m", "max abs e_y [m]", 3),
               ("time_above_0p4g_s", "time above 0.4 g [s]", 2))


def columns(rows: list[dict[str, Any]], varied: tuple[str, ...] = ()) -> list[str]:
    """The columns of ``rows``: identity, varied values, status, then the metrics as they come."""
    front = [*IDENTITY, *varied, *STATUS]
    seen = dict.fromkeys(front)
    for row in rows:
        seen.update(dict.fromkeys(row))
    return list(seen)


def results_table(rows: list[dict[str, Any]], varied: tuple[str, ...] = ()):
    """``rows`` as a pyarrow Table, a column per key that any row has (null where a row has
    none: a failed run has no metrics); a column whose values are of mixed kinds is written as
    strings."""
    import pyarrow as pa

    arrays, names = [], []
    for name in columns(rows, varied):
        values = [row.get(name) for row in rows]
        try:
            array = pa.array(values, pa.string() if name in STRINGS else None)
        except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError):
            array = pa.array([None if v is None else str(v) for v in values], pa.string())
        arrays.append(array)
        names.append(name)
    return pa.Table.from_arrays(arrays, names=names)


def write_results(rows: list[dict[str, Any]], path: Path, varied: tuple[str, ...] = ()) -> None:
    """results.parquet, written whole to a file beside it and moved into place."""
    import pyarrow.parquet as pq

    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(results_table(rows, varied), tmp)
    os.replace(tmp, path)


def _fmt(v: Any, digits: int = 3) -> str:
    if isinstance(v, float):
        return "nan" if np.isnan(v) else f"{v:.{digits}f}"
    return "-" if v is None else str(v)


def _value(v: Any) -> str:
    """A varied value, as short as it reads."""
    return f"{v:.6g}" if isinstance(v, float) else _fmt(v)


def _values(rows: list[dict[str, Any]], column: str) -> np.ndarray:
    v = np.array([r.get(column) for r in rows if isinstance(r.get(column), int | float)],
                 dtype=float)
    return v[np.isfinite(v)]


def _groups(spec: CampaignSpec, rows: list[dict[str, Any]]
            ) -> list[tuple[tuple[Any, ...], list[dict[str, Any]]]]:
    """The rows by (profile, controller, grid values...), in the spec's order."""
    grid_keys = [g.key for g in spec.grids]
    out: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for row in rows:
        key = (row["profile"], row["controller"], *(row.get(k) for k in grid_keys))
        out.setdefault(key, []).append(row)
    order = {p: i for i, p in enumerate(spec.profiles)}
    ctl = {c: i for i, c in enumerate(spec.controllers)}
    return sorted(out.items(), key=lambda kv: (order.get(kv[0][0], 99), ctl.get(kv[0][1], 99),
                                               min(r["grid"] for r in kv[1])))


def _params(spec: CampaignSpec, row: dict[str, Any]) -> str:
    values = ", ".join(f"{v.key} = {_value(row.get(v.key))}" for v in spec.vary)
    return (f"run {row['run']}, sensor seed {row['seed']}" + (f", {values}" if values else "")
            + f" (key {row['key']})")


def campaign_report(spec: CampaignSpec, rows: list[dict[str, Any]], total: int,
                    elapsed_s: float, ran: int, cluster: str,
                    figures: list[Path] | None = None) -> str:
    """report.md of a campaign: what ran, the distributions per profile and controller (and
    grid point), the worst cases, the failures and the ``figures`` (paths relative to the
    report; None or empty: none were drawn)."""
    grid_keys = [g.key for g in spec.grids]
    ok = [r for r in rows if r.get("status") == "ok"]
    recorded = sum(bool(r.get("recording")) for r in ok)
    run_times = _values(ok, "run_time_s")
    lines = [f"# Campaign {spec.name}", "",
             f"Base scenario `{spec.base.name}` ({spec.base.duration_s:g} s), {spec.runs} "
             f"run{'s' * (spec.runs > 1)} x {spec.grid_points} grid point"
             f"{'s' * (spec.grid_points > 1)} x profiles {', '.join(spec.profiles)} x "
             f"controllers {', '.join(spec.controllers)} = {total} runs, seed {spec.seed}; "
             f"lockstep, {recorded} recorded (`--record`: recordings/KEY/traffic.mcap). "
             f"{len(rows)} of {total} have a row, {len(ok)} ok.",
             "",
             f"This session ran {ran} of them in {elapsed_s:.1f} s on {cluster}"
             + (f"; a run took {np.median(run_times):.2f} s (median; max "
                f"{run_times.max():.2f} s) on its worker." if run_times.size else "."), ""]
    if spec.vary:
        lines += ["| varied | how |", "| --- | --- |"]
        lines += [f"| `{v.key}` | {v.describe()} |" for v in spec.vary]
        lines += ["", "Every run also has its own sensor seed (`sensors.seed`), drawn with its "
                  "values from the spec's seed and the run's number.", ""]
    head = ["profile", "controller", *[f"`{k}`" for k in grid_keys], "ok", "not ok"]
    for _, label, _ in DISTRIBUTED:
        head += [f"{label} p{q}" for q in QUANTILES] + [f"{label} max"]
    head += [f"time above 0.4 g > {TIME_ABOVE_BUDGET_S:g} s",
             f"> the path's own + {TIME_ABOVE_BUDGET_S:g} s", "steering limits broken",
             "left the road"]
    lines += ["## Distributions", "",
              "Over the runs that finished (ok); the shares are of those runs. The path's own "
              "is the time the reference itself asks for more than 0.4 g at the run's speed "
              "(0.32 s for the paper's lane change at 80 km/h): the share beyond it is the one "
              "a controller answers for.", "",
              "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    groups = _groups(spec, rows)
    worst: list[str] = []
    for key, group in groups:
        good = [r for r in group if r.get("status") == "ok"]
        cells = [*map(_value, key), str(len(good)), str(len(group) - len(good))]
        for column, _, digits in DISTRIBUTED:
            v = _values(good, column)
            cells += ([_fmt(float(np.percentile(v, q)), digits) for q in QUANTILES]
                      + [_fmt(float(v.max()), digits)] if v.size else ["-"] * (len(QUANTILES) + 1))
        above = _values(good, "time_above_0p4g_s")
        beyond = [r for r in good if isinstance(r.get("time_above_0p4g_s"), int | float)
                  and isinstance(r.get("path_time_above_0p4g_s"), int | float)
                  and r["time_above_0p4g_s"] > r["path_time_above_0p4g_s"]
                  + TIME_ABOVE_BUDGET_S]
        n = max(len(good), 1)
        cells += [f"{np.sum(above > TIME_ABOVE_BUDGET_S) / n:.1%}" if good else "-",
                  f"{len(beyond) / n:.1%}" if good else "-",
                  f"{sum(r.get('steering_limits_respected') is False for r in good) / n:.1%}"
                  if good else "-",
                  f"{sum(r.get('stayed_on_road') is False for r in good) / n:.1%}"
                  if good else "-"]
        lines.append("| " + " | ".join(cells) + " |")
        for column, _, _ in DISTRIBUTED:
            finite = [r for r in good if _values([r], column).size]
            if finite:
                w = max(finite, key=lambda r, c=column: r[c])
                worst.append(f"- {' / '.join(map(_value, key))}, the largest {column}: max abs "
                             f"e_y {_fmt(w.get('max_abs_e_y_m'), 3)} m, "
                             f"{_fmt(w.get('time_above_0p4g_s'), 2)} s above 0.4 g, max abs a_y "
                             f"{_fmt(w.get('max_abs_a_y_mps2'), 2)} m/s^2; {_params(spec, w)}")
    lines += ["", "## Worst cases", "",
              "The run with the largest max abs e_y, and the one longest above 0.4 g, of each "
              "row above.", "", *(worst or ["(no run finished)"]), ""]
    bad = [r for r in rows if r.get("status") != "ok"]
    lines += ["## Failures", ""]
    if not bad:
        lines += ["None: every run finished.", ""]
    else:
        counts = Counter((r.get("status"), r.get("error")) for r in bad)
        lines += [f"{len(bad)} run{'s' * (len(bad) > 1)} did not finish (failed: the run "
                  "raised, a rerun skips it; lost: its worker died, a rerun retries it):", ""]
        for (status, error), n in counts.most_common(10):
            first = next(r for r in bad if (r.get("status"), r.get("error")) == (status, error))
            lines.append(f"- {n} x {status}: `{error}`; e.g. {_params(spec, first)}")
        if len(counts) > 10:
            lines.append(f"- and {len(counts) - 10} other errors (results.parquet has them all)")
        lines.append("")
    lines += ["## Figures", ""]
    if figures:
        lines += [f"![{p.stem}]({p.as_posix()})" for p in figures] + [""]
    else:
        lines += ["None drawn: they need matplotlib (`pip install 'tubesteer[hil]'`), and a "
                  "run that finished.", ""]
    lines += ["Every row, with every metric, is in `results.parquet`; rerun with "
              f"`python -m hil campaign {spec.source} --out DIR`.", ""]
    return "\n".join(lines)
