"""The fault matrix: every case of the catalogue (``hil/fault_catalogue.toml``) run in lockstep
and judged against the reaction it states, for ``python -m hil faults``.

Each case is the catalogue's base scenario with the case's faults (:mod:`hil.faults`) and
scenario values. What is measured, from the run: the detection time (the first cycle at or
after the fault's start whose mode is not ACTIVE, less the start), the modes and EPS states
seen from the start on, the first reason, the worst |e_y| the controller is judged on from the
start to a second after the last fault ends, the limit violations (the controller's commands
beyond 25 deg or a 15 deg/s step, and the commands the EPS took beyond 25 deg or, while it
followed them, faster than 15 deg/s), and the frames
the recorder missed of those put on the bus, and the reasons the EPS refused frames for. A case
passes when every
expectation it states holds, no command breaks a limit and the recorder missed nothing.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Callable, Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from importlib import resources
from itertools import groupby
from pathlib import Path
from typing import Any

import numpy as np

from controller.law.limiter import SteeringLimits
from controller.node.modes import FaultReason, Mode
from controller.node.params import ControllerParams
from dbc.codec import RejectReason, VehicleDatabase, load_database
from hil.faults import Fault, FaultError, parse_faults
from hil.harness import RunData, RunSpec, judged_mask, run_lockstep, truth_arrays
from hil.scenario import Scenario, ScenarioError, load_scenario, with_values
from plant_emulator.eps_states import ActuatorMode, CommandRejection

#: the EPS's states by their DBC names (SteeringStatus.ActuatorState's value table)
EPS_STATES = {"Off": ActuatorMode.OFF, "Ready": ActuatorMode.READY,
              "Active": ActuatorMode.ACTIVE, "HoldOnTimeout": ActuatorMode.HOLD_ON_TIMEOUT,
              "ReturnToCentre": ActuatorMode.RETURN_TO_CENTRE, "Fault": ActuatorMode.FAULT}
#: how long after the last fault ends the worst |e_y| is still the fault's [s]
AFTERMATH_S = 1.0
_CASE_KEYS = {"name", "reaction", "modes", "forbid", "detect_s", "final", "eps", "reason",
              "values", "faults", "at_s", "eps_refuses", "controller_refuses"}


class CatalogueError(ValueError):
    """A catalogue that cannot be used; the message names the case and the key."""


@dataclass(frozen=True)
class FaultCase:
    """One row of the matrix: the faults, and the reaction they must produce."""

    name: str
    reaction: str
    faults: tuple[Fault, ...]
    values: Mapping[str, Any]
    at_s: float
    end_s: float
    modes: tuple[Mode, ...] = ()
    forbid: tuple[Mode, ...] = ()
    detect_s: float | None = None
    final: Mode | None = None
    eps: tuple[ActuatorMode, ...] = ()
    reason: FaultReason | None = None
    #: why the EPS must have refused frames (codec RejectReason or CommandRejection names)
    eps_refuses: tuple[str, ...] = ()
    #: why the controller must have refused frames (codec RejectReason names)
    controller_refuses: tuple[str, ...] = ()


@dataclass(frozen=True)
class Catalogue:
    base: str
    duration_s: float
    cases: tuple[FaultCase, ...]


def default_catalogue_path() -> Path:
    return Path(str(resources.files("hil").joinpath("fault_catalogue.toml")))


def load_catalogue(path: str | Path | None = None,
                   db: VehicleDatabase | None = None) -> Catalogue:
    """The catalogue file (default: the packaged one); a CatalogueError names the bad key."""
    p = Path(path) if path is not None else default_catalogue_path()
    try:
        doc = tomllib.loads(p.read_text())
    except OSError as exc:
        raise CatalogueError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise CatalogueError(f"{p}: not valid TOML: {exc}") from None
    db = db or load_database()
    base = doc.get("base")
    duration = doc.get("duration_s")
    if not isinstance(base, str) or isinstance(duration, bool) or \
            not isinstance(duration, int | float) or not 0 < duration <= 600:
        raise CatalogueError(f"{p}: needs base = SCENARIO and 0 < duration_s <= 600")
    raw = doc.get("case")
    if not isinstance(raw, list) or not raw:
        raise CatalogueError(f"{p}: needs [[case]] tables")
    cases = tuple(_case(c, db, f"{p}: case[{i}]") for i, c in enumerate(raw))
    names = [c.name for c in cases]
    if len(set(names)) != len(names):
        raise CatalogueError(f"{p}: case names must be unique")
    return Catalogue(base, float(duration), cases)


def _case(table: Any, db: VehicleDatabase, where: str) -> FaultCase:
    if not isinstance(table, Mapping):
        raise CatalogueError(f"{where}: must be a table")
    unknown = set(table) - _CASE_KEYS
    if unknown:
        raise CatalogueError(f"{where}: unknown keys {sorted(unknown)}")
    name = table.get("name")
    if not isinstance(name, str) or not name:
        raise CatalogueError(f"{where}.name must be a non-empty string")
    where = f"{where} ({name})"
    try:
        faults = parse_faults(table.get("faults", []), db, where)
    except FaultError as exc:
        raise CatalogueError(str(exc)) from None
    values = table.get("values", {})
    if not isinstance(values, Mapping):
        raise CatalogueError(f"{where}.values must be a table of dotted keys")
    at = table.get("at_s", min((f.at_s for f in faults), default=None))
    if isinstance(at, bool) or not isinstance(at, int | float) or at < 0:
        raise CatalogueError(f"{where}: needs faults, or at_s for a case made of values")
    end = max((f.end_s for f in faults), default=float(at))

    def enum_list(key: str, kind: Callable[[str], Any]) -> tuple:
        items = table.get(key, [])
        if not isinstance(items, list):
            raise CatalogueError(f"{where}.{key} must be an array of names")
        return tuple(kind(x) for x in items)

    def mode(text: Any) -> Mode:
        if text not in Mode.__members__:
            raise CatalogueError(f"{where}: {text!r} is not a mode ({', '.join(Mode.__members__)})")
        return Mode[text]

    def eps_state(text: Any) -> ActuatorMode:
        if text not in EPS_STATES:
            raise CatalogueError(f"{where}: {text!r} is not an EPS state "
                                 f"({', '.join(EPS_STATES)})")
        return EPS_STATES[text]

    reason = table.get("reason")
    if reason is not None and reason not in FaultReason.__members__:
        raise CatalogueError(f"{where}.reason = {reason!r}: not a FaultReason")
    detect = table.get("detect_s")
    if detect is not None and (isinstance(detect, bool) or not isinstance(detect, int | float)
                               or detect <= 0):
        raise CatalogueError(f"{where}.detect_s must be a positive number")
    final = table.get("final")
    def reasons(key: str, known: set[str]) -> tuple[str, ...]:
        given = table.get(key, [])
        if not isinstance(given, list) or not all(r in known for r in given):
            raise CatalogueError(f"{where}.{key} = {given!r}: a list of reasons "
                                 f"({', '.join(sorted(known))})")
        return tuple(given)

    eps_refuses = reasons("eps_refuses", {*RejectReason.__members__,
                                          *CommandRejection.__members__})
    controller_refuses = reasons("controller_refuses", set(RejectReason.__members__))
    return FaultCase(name=name, reaction=str(table.get("reaction", "")), faults=faults,
                     values=dict(values), at_s=float(at), end_s=float(end),
                     modes=enum_list("modes", mode), forbid=enum_list("forbid", mode),
                     detect_s=None if detect is None else float(detect),
                     final=None if final is None else mode(final),
                     eps=enum_list("eps", eps_state),
                     reason=None if reason is None else FaultReason[reason],
                     eps_refuses=eps_refuses, controller_refuses=controller_refuses)


def case_scenario(base: Scenario, case: FaultCase, duration_s: float) -> Scenario:
    scenario = with_values(base, dict(case.values)) if case.values else base
    return replace(scenario, name=f"{base.name}+{case.name}", duration_s=duration_s,
                   faults=case.faults)


def _in_order(wanted: tuple, seen: list) -> bool:
    """Whether ``wanted`` appears in ``seen`` in this order (not necessarily adjacent)."""
    it = iter(seen)
    return all(any(s == w for s in it) for w in wanted)


def judge(case: FaultCase, data: RunData) -> dict[str, Any]:
    """The case's row of the matrix from its run (module docstring)."""
    after = [c for c in data.cycles if c.time_s >= case.at_s - 1e-9]
    modes = [m for m, _ in groupby(c.mode for c in after)]
    first = next((c for c in after if c.mode is not Mode.ACTIVE), None)
    detection = None if first is None else first.time_s - case.at_s
    reason = None if first is None else first.reason
    truth = truth_arrays(data)
    judged = judged_mask(data, truth)
    window = judged & (truth["time_s"] >= case.at_s) & (truth["time_s"]
                                                        <= case.end_s + AFTERMATH_S)
    e_y = np.abs(truth["e_y_m"][window])
    states = [int(s.actuator_state) for s in data.truth if s.time_s >= case.at_s - 1e-9]
    eps_seen = [ActuatorMode(s) for s, _ in groupby(states)]
    violations = _limit_violations(data)
    lost = data.frames_sent - data.frames_recorded
    checks = {
        "modes": _in_order(case.modes, modes),
        "forbid": not any(m in modes for m in case.forbid),
        "detect": case.detect_s is None or (detection is not None
                                            and detection <= case.detect_s + 1e-9),
        "final": case.final is None or (bool(data.cycles) and data.cycles[-1].mode is case.final),
        "eps": _in_order(case.eps, eps_seen),
        "reason": case.reason is None or reason is case.reason,
        "eps_refuses": all(data.plant_rejections.get(r, 0) > 0 for r in case.eps_refuses),
        "controller_refuses": all(data.controller_rejections.get(RejectReason[r].value, 0) > 0
                                  for r in case.controller_refuses),
        "limits": violations == 0,
        "recorder": lost == 0,
    }
    return {
        "fault": case.name,
        "expected": case.reaction,
        "detection_s": detection,
        "first_reason": None if reason is None else reason.name,
        "modes_seen": [m.name for m in modes],
        "eps_seen": [next(k for k, v in EPS_STATES.items() if v is s) for s in eps_seen],
        "worst_abs_e_y_m": float(e_y.max()) if e_y.size else None,
        "limit_violations": violations,
        "recorder_lost_frames": lost,
        "plant_rejections": data.plant_rejections,
        "controller_rejections": data.controller_rejections,
        "failed_checks": [k for k, ok in checks.items() if not ok],
        "verdict": "pass" if all(checks.values()) else "FAIL",
    }


def _limit_violations(data: RunData) -> int:
    """The controller's commands beyond the setup's limits (25 deg and 15 deg/s unless tighter)
    in angle or in the step from the one before (as sent, cycle by cycle), and the EPS's
    accepted commands beyond the angle or, while it follows them, moving faster than the rate
    (:func:`_accepted_too_fast`). (A forging sender's frames are on the bus too: which of them
    the EPS takes is its acceptance check's business, and its accepted command is what is
    checked.)"""
    limits = data.setup.limits if data.setup is not None else SteeringLimits()
    tol = 1e-9
    angles = np.array([c.command.angle_rad for c in data.cycles])
    bad = int(np.sum(np.abs(angles) > limits.max_angle_rad + tol))
    if angles.size > 1:
        bad += int(np.sum(np.abs(np.diff(angles)) > limits.max_step_rad + tol))
    accepted = np.array([s.command_angle_rad for s in data.truth])
    beyond = np.abs(accepted) > limits.max_angle_rad + tol
    # each accepted command beyond once, not once per truth sample it lasts
    bad += int(np.sum(beyond[1:] & ~beyond[:-1]) + (beyond[:1].sum() if beyond.size else 0))
    return bad + _accepted_too_fast(data, limits)


def _accepted_too_fast(data: RunData, limits: SteeringLimits) -> int:
    """The moves of the EPS's accepted command, while it follows, that are faster than the
    rate limit. The truth is sampled (every ``dt``), so a move's time is known to a sample:
    each move is judged against the time since the one before it, and the distance the command
    has moved since the EPS began to follow against the time since then, each with a sample
    more and one quantum of the wire for the rounding. A sustained excess (full steps 10 ms
    apart) shows in the second, a jump in the first. The move with which the EPS begins to
    follow takes the wheel where it is (the EPS's own engage check), at most two cycles' step
    from it."""
    truth = data.truth
    if len(truth) < 2:
        return 0
    t = np.array([s.time_s for s in truth])
    accepted = np.array([s.command_angle_rad for s in truth])
    wheel = np.array([s.steer_angle_loop_rad for s in truth])
    following = np.array([s.actuator_state == ActuatorMode.ACTIVE for s in truth])
    dt = float(np.median(np.diff(t)))
    rate, slack = limits.max_rate_radps, limits.quantum_rad + 1e-9
    bad = 0
    start = previous = None  # the sample the EPS began to follow at, and the last move's
    travelled = 0.0
    for k in range(1, len(truth)):
        if not following[k]:
            start = previous = None
            continue
        if not following[k - 1]:
            start = previous = None
        if accepted[k] == accepted[k - 1]:
            if following[k] and start is None:
                start, travelled = k, 0.0
            continue
        step = abs(accepted[k] - accepted[k - 1])
        if start is None:  # the engagement: from the wheel
            bad += int(abs(accepted[k] - wheel[k - 1]) > rate * 2.0 * limits.sample_time_s
                       + slack)
            start, previous, travelled = k, k, 0.0
            continue
        travelled += step
        since = t[previous if previous is not None else start]
        bad += int(step > rate * (t[k] - since + dt) + slack
                   or travelled > rate * (t[k] - t[start] + dt) + slack)
        previous = k
    return bad


def run_matrix(catalogue: Catalogue, spec: RunSpec | None = None,
               on_row: Callable[[dict[str, Any]], None] | None = None, *,
               setup: ControllerParams | None = None, workers: int = 1) -> list[dict[str, Any]]:
    """Every case of ``catalogue``, its rows in the catalogue's order, on ``workers``
    processes (the cases are independent runs); ``on_row`` sees each row as it is judged.
    ``setup``: the controller's parameters (a config file's), else the profile's defaults."""
    try:
        base = load_scenario(catalogue.base)
    except ScenarioError as exc:
        raise CatalogueError(f"base: {exc}") from None
    spec = spec or RunSpec("robust")
    jobs = [(case_scenario(base, case, catalogue.duration_s), case, spec, setup)
            for case in catalogue.cases]
    if workers <= 1:
        rows = []
        for job in jobs:
            rows.append(_run_case(*job))
            if on_row is not None:
                on_row(rows[-1])
        return rows
    with ProcessPoolExecutor(min(workers, len(jobs))) as pool:
        futures = {pool.submit(_run_case, *job): i for i, job in enumerate(jobs)}
        done: dict[int, dict[str, Any]] = {}
        for future in as_completed(futures):
            done[futures[future]] = future.result()
            if on_row is not None:
                on_row(done[futures[future]])
    return [done[i] for i in range(len(jobs))]


def _run_case(scenario: Scenario, case: FaultCase, spec: RunSpec,
              setup: ControllerParams | None) -> dict[str, Any]:
    """One case's run and its row (in a worker process, or in this one)."""
    return judge(case, run_lockstep(scenario, spec, setup=setup))


def markdown(rows: list[dict[str, Any]], catalogue: Catalogue, label: str) -> str:
    """faults.md: the matrix as a table."""
    passed = sum(r["verdict"] == "pass" for r in rows)
    lines = [f"# Fault matrix: {label} on {catalogue.base}", "",
             f"{passed} of {len(rows)} cases pass. Faults start at the case's time (3.0 s: "
             "mid lane change); detection is the first cycle not ACTIVE after it. Made by "
             "`python -m hil faults`.", "",
             "| fault | expected | detection | reaction seen | EPS | refused (EPS; controller) | "
             "worst e_y | limit violations | recorder lost | verdict |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        detect = "-" if r["detection_s"] is None else f"{r['detection_s'] * 1000:.0f} ms"
        reason = f" ({r['first_reason']})" if r["first_reason"] else ""
        e_y = "-" if r["worst_abs_e_y_m"] is None else f"{r['worst_abs_e_y_m']:.3f} m"
        verdict = r["verdict"] + (f": {', '.join(r['failed_checks'])}"
                                  if r["failed_checks"] else "")
        # the controller counts by the reason's value (lower case), the EPS by its name
        refused = "; ".join(", ".join(f"{k.upper()} {v}" for k, v in sorted(counts.items()))
                            or "-" for counts in (r["plant_rejections"],
                                                  r["controller_rejections"]))
        lines.append(f"| {r['fault']} | {r['expected']} | {detect}{reason} | "
                     f"{' > '.join(r['modes_seen'])} | {' > '.join(r['eps_seen'])} | {refused} | "
                     f"{e_y} | "
                     f"{r['limit_violations']} | {r['recorder_lost_frames']} | {verdict} |")
    return "\n".join(lines) + "\n"


def write_outputs(rows: list[dict[str, Any]], catalogue: Catalogue, label: str,
                  out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)

    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    (out / "faults.json").write_text(json.dumps(
        [{k: clean(v) for k, v in r.items()} for r in rows], indent=1) + "\n")
    (out / "faults.md").write_text(markdown(rows, catalogue, label))
