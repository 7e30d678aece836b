"""Scenario files (TOML) -> a typed :class:`Scenario`.

A scenario file holds the harness's own keys and the plant's tables:

    name, group ("paper" | "stress" | "check"), description, duration_s   harness
    driver_steers = "straight" (default) | "path": what the emulated driver's hands do where
                  the EPS does not follow the controller: hold the wheel straight, or steer
                  along the reference path (the plant's route, :mod:`plant_emulator.driver`)
    [path]        kind = "double_lane_change" | "falcone_tanh" | "circle" | "lateral_step"
                  | "iso3888_1" | "winding_road" | "csv" (with file = "path.csv", relative to
                  the scenario file), and the keyword arguments of the matching generator in
                  :mod:`hil.geometry` (winding_road: :func:`hil.winding_road.winding_road`, a
                  road drawn from ``seed``, its curves sized for the scenario's top speed:
                  ``[initial]``'s or ``[driver]``'s set speed, the higher);
                  iso3888_1 also takes line = "centre" (default) | "planned" (the
                  smoothest line inside the cones, :func:`hil.cones.corridor_line`,
                  line_margin_m from each gate's limits, 0.15 m by default)
    [controller]  optional: offset_free = true (the estimator's disturbance state)
    [[faults]]    faults injected on the bus of a lockstep run (:mod:`hil.faults`)
    [vehicle] [road] [actuator] [sensors] [initial] [driver]
                  the plant emulator's tables (:mod:`plant_emulator.config`)

Where ``[initial]`` gives no pose, the car starts on the path's first point with its heading.
The packaged scenarios live in ``hil/scenarios``; a name without ``.toml`` is looked up there.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import tomli_w

from controller.law.path import ReferencePath
from controller.law.path_file import load_csv
from dbc.codec import load_database
from hil import cones, geometry
from hil.faults import Fault, FaultError, parse_faults
from hil.winding_road import winding_road
from plant_emulator.config import PlantConfig, plant_config_from_dict

PAPER_MATRIX = (
    "paper_60kph_mu04_nominal", "paper_60kph_mu04_light", "paper_60kph_mu04_bank",
    "paper_80kph_mu06_nominal", "paper_80kph_mu06_light", "paper_80kph_mu06_bank",
)
GROUPS = ("paper", "stress", "check")
HARNESS_KEYS = {"name", "group", "description", "duration_s", "path", "controller",
                "driver_steers", "faults"}
DRIVER_STEERS = ("straight", "path")
#: at most this many route points go to the plant (a longer path is thinned evenly)
MAX_ROUTE_POINTS = 20_000
PLANT_TABLES = {"vehicle", "road", "actuator", "sensors", "initial", "driver"}


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class Corridors:
    """Cone corridors of the scenario (ISO 3888-1) and the car's footprint for strikes."""

    layout: cones.ConeLayout
    vehicle_length_m: float
    vehicle_width_m: float


@dataclass(frozen=True, eq=False)
class Scenario:
    name: str
    group: str
    description: str
    duration_s: float
    path: ReferencePath
    path_table: dict[str, Any]
    plant: PlantConfig
    offset_free: bool
    corridors: Corridors | None
    source: str
    text: str
    #: faults injected on the bus (lockstep runs)
    faults: tuple[Fault, ...] = ()

    @property
    def speed_mps(self) -> float:
        return self.plant.initial.speed_mps

    @property
    def peak_demand_mps2(self) -> float:
        """The reference's own lateral-acceleration demand, v^2 max |kappa| [m/s^2]."""
        return geometry.peak_lateral_acceleration_mps2(self.path, self.speed_mps)


def scenario_dir() -> Path:
    return Path(str(resources.files("hil").joinpath("scenarios")))


def available() -> list[str]:
    return sorted(p.stem for p in scenario_dir().glob("*.toml"))


def resolve(name_or_file: str) -> Path:
    p = Path(name_or_file)
    if p.suffix == ".toml" or p.exists():
        return p
    packaged = scenario_dir() / f"{name_or_file}.toml"
    if packaged.exists():
        return packaged
    raise ScenarioError(f"no scenario {name_or_file!r}: not a file, and not one of "
                        f"{', '.join(available())}")


def load_scenario(name_or_file: str) -> Scenario:
    path = resolve(name_or_file)
    try:
        text = path.read_text()
        doc = tomllib.loads(text)
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from exc
    except RecursionError:
        raise ScenarioError(f"{path}: not valid TOML: arrays or tables nested too deep") from None
    return scenario_from_dict(doc, source=str(path), text=text)


#: plant keys that set the same field as another: setting one drops the other from its table
SAME_FIELD = {"speed_kmh": "speed_mps", "speed_mps": "speed_kmh",
              "yaw_deg": "yaw_rad", "yaw_rad": "yaw_deg"}
#: the top-level keys :func:`with_values` sets; every other key is ``TABLE.KEY``
VALUE_KEYS = {"duration_s", "driver_steers"}


def with_values(scenario: Scenario, values: dict[str, Any]) -> Scenario:
    """The scenario with ``values`` set by dotted key into its tables (``road.friction``,
    ``vehicle.mass_kg``, ``initial.speed_kmh``, ``path.offset_m``, ``sensors.seed``) or as a
    top-level key (``duration_s``), rebuilt from its text (which then says so, for a real-time
    plant). A key that sets the same field as one the table has (speed_kmh for speed_mps)
    replaces it. A key outside the tables, or a value the scenario refuses, gives a
    ScenarioError."""
    if not scenario.text:
        raise ScenarioError(f"scenario {scenario.name!r} has no text to rebuild from")
    doc = tomllib.loads(scenario.text)
    doc["duration_s"] = scenario.duration_s  # a duration set on the Scenario itself holds
    tables = PLANT_TABLES | {"path"}
    for dotted, value in values.items():
        table, _, key = dotted.partition(".")
        if dotted in VALUE_KEYS:
            doc[dotted] = value
            continue
        if table not in tables or not key or "." in key:
            raise ScenarioError(f"{dotted}: not a scenario key: want TABLE.KEY with TABLE one "
                                f"of {', '.join(sorted(tables))}, or {', '.join(VALUE_KEYS)}")
        sub = doc.get(table, {})
        doc[table] = {**{k: v for k, v in sub.items() if k != SAME_FIELD.get(key)}, key: value}
    said = ", ".join(f"{k} = {v!r}" for k, v in values.items())
    text = f"# {scenario.source} with {said}\n" + tomli_w.dumps(doc)
    return scenario_from_dict(doc, source=scenario.source, text=text)


def as_shadow(scenario: Scenario) -> Scenario:
    """The scenario driven by the driver with a controller in its shadow: the driver never
    engages and steers along the path (``driver_steers = "path"``); the driver's scheduled
    actions and the disengage time are dropped (there is nothing to take over)."""
    if not scenario.text:
        raise ScenarioError(f"scenario {scenario.name!r} has no text to rebuild from")
    doc = tomllib.loads(scenario.text)
    doc["duration_s"] = scenario.duration_s
    doc["driver_steers"] = "path"
    driver = {k: v for k, v in doc.get("driver", {}).items()
              if k not in ("events", "disengage_at_s")}
    doc["driver"] = {**driver, "engage_at_s": NEVER_S}
    text = f"# {scenario.source}, driven by the driver (shadow mode)\n" + tomli_w.dumps(doc)
    return scenario_from_dict(doc, source=scenario.source, text=text)


#: an engage time that never comes (the plant's largest)
NEVER_S = 1e6


def with_speed(scenario: Scenario, speed_mps: float) -> Scenario:
    """The scenario driven at ``speed_mps`` [m/s]: the initial speed and the driver's set speed
    both (:func:`with_values`)."""
    where = f"--speed-kmh {speed_mps * 3.6:g}"
    if isinstance(speed_mps, bool) or not math.isfinite(speed_mps) or speed_mps <= 0.0:
        raise ScenarioError(f"{where}: the speed must be finite and > 0")
    speed = float(speed_mps)
    try:
        return with_values(scenario, {"initial.speed_mps": speed, "driver.speed_mps": speed})
    except ScenarioError as exc:
        raise ScenarioError(f"{where}: {exc}") from None


def _number(doc: dict[str, Any], key: str, source: str, positive: bool = True) -> float:
    value = doc.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(f"{source}: {key} must be a finite number, got {value!r}")
    try:
        number = float(value)
    except OverflowError:  # TOML's integers are 64-bit, tomllib's are not
        raise ScenarioError(f"{source}: {key} is out of range") from None
    if not math.isfinite(number):
        raise ScenarioError(f"{source}: {key} must be a finite number, got {value!r}")
    if positive and number <= 0:
        raise ScenarioError(f"{source}: {key} must be positive, got {value!r}")
    return number


def scenario_from_dict(doc: dict[str, Any], source: str = "scenario", text: str = "") -> Scenario:
    unknown = set(doc) - HARNESS_KEYS - PLANT_TABLES
    if unknown:
        raise ScenarioError(f"{source}: unknown keys {sorted(unknown)}")
    name = doc.get("name")
    if not isinstance(name, str) or not name:
        raise ScenarioError(f"{source}: name must be a non-empty string")
    group = doc.get("group", "check")
    if group not in GROUPS:
        raise ScenarioError(f"{source}: group must be one of {GROUPS}, got {group!r}")
    duration = _number(doc, "duration_s", source)
    table = doc.get("path")
    if not isinstance(table, dict):
        raise ScenarioError(f"{source}: a [path] table is required")
    try:
        plant = plant_config_from_dict(doc, source=source)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc
    # a road drawn for a speed is drawn for the fastest the scenario's driver will go
    top_speed = max(plant.initial.speed_mps, plant.driver.speed_mps or 0.0)
    path, corridors = _build_path(dict(table), source, top_speed)
    initial_table = doc.get("initial", {})
    if not any(k in initial_table for k in ("x_m", "y_m", "yaw_deg", "yaw_rad")):
        start = path.sample(0.0)
        plant = replace(plant, initial=replace(plant.initial, x_m=start.x_m, y_m=start.y_m,
                                               yaw_rad=start.heading_rad))
    steers = doc.get("driver_steers", "straight")
    if steers not in DRIVER_STEERS:
        raise ScenarioError(f"{source}: driver_steers must be one of {DRIVER_STEERS}, "
                            f"got {steers!r}")
    if steers == "path":
        step = max(1, -(-len(path.x_m) // MAX_ROUTE_POINTS))
        xs = [float(v) for v in path.x_m[::step]]
        ys = [float(v) for v in path.y_m[::step]]
        if step > 1 and xs[-1] != float(path.x_m[-1]):
            xs.append(float(path.x_m[-1]))
            ys.append(float(path.y_m[-1]))
        plant = replace(plant, driver=replace(plant.driver, route_x_m=tuple(xs),
                                              route_y_m=tuple(ys)))
    ctrl = doc.get("controller", {})
    if not isinstance(ctrl, dict) or set(ctrl) - {"offset_free"}:
        raise ScenarioError(f"{source}: [controller] takes only offset_free")
    offset_free = ctrl.get("offset_free", False)
    if not isinstance(offset_free, bool):
        raise ScenarioError(f"{source}: controller.offset_free must be true or false")
    faults: tuple[Fault, ...] = ()
    if "faults" in doc:
        try:
            faults = parse_faults(doc["faults"], load_database(), source)
        except FaultError as exc:
            raise ScenarioError(str(exc)) from None
    return Scenario(name=name, group=group, description=str(doc.get("description", "")),
                    duration_s=duration, path=path, path_table=table, plant=plant,
                    offset_free=offset_free, corridors=corridors, source=source, text=text,
                    faults=faults)


def _build_path(table: dict[str, Any], source: str,
                speed_mps: float) -> tuple[ReferencePath, Corridors | None]:
    kind = table.pop("kind", None)
    where = f"{source}: [path]"
    try:
        if kind == "double_lane_change":
            return geometry.double_lane_change(**table).path(), None
        if kind == "lateral_step":
            return geometry.lateral_step(**table).path(), None
        if kind == "falcone_tanh":
            return geometry.FalconeTanhPath(**table).path(), None
        if kind == "circle":
            return geometry.circle(**table), None
        if kind == "winding_road":
            return winding_road(speed_mps=speed_mps, **table), None
        if kind == "iso3888_1":
            length = float(table.pop("vehicle_length_m", 4.6))
            width = float(table.get("vehicle_width_m", 1.8))
            line = table.pop("line", "centre")
            margin = table.pop("line_margin_m", 0.15)
            layout = cones.iso3888_1_layout(**table)
            if line == "centre":
                path = cones.iso3888_1_centreline(layout).path()
            elif line == "planned":
                path = cones.corridor_line(layout, length, margin_m=margin)
            else:
                raise ScenarioError(f"{where}: line must be 'centre' or 'planned', got {line!r}")
            return path, Corridors(layout, length, width)
        if kind == "csv":
            file = table.pop("file", None)
            if not isinstance(file, str):
                raise ScenarioError(f"{where} kind = 'csv' needs file = 'PATH.csv'")
            return load_csv(Path(source).parent / file), None
    except TypeError as exc:
        raise ScenarioError(f"{where}: {exc}") from exc
    except ValueError as exc:
        raise ScenarioError(f"{where}: {exc}") from exc
    raise ScenarioError(f"{where}: kind must be double_lane_change, lateral_step, falcone_tanh, "
                        f"circle, iso3888_1, winding_road or csv, got {kind!r}")
