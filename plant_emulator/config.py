"""The plant's configuration, and its parser from the plant tables of a scenario TOML file.

A scenario file may hold other tables (the path, the controller, the run); this module reads only
the plant's: ``[vehicle]``, ``[road]``, ``[actuator]``, ``[sensors]``, ``[initial]``, ``[driver]``,
all optional, every key optional (defaults: the paper's nominal car on a dry flat road, the
default EPS and sensors of :mod:`plant_emulator.actuator` and :mod:`plant_emulator.sensors`).
An unknown key, a value of the wrong type, out of its range or not finite is refused with a
:class:`PlantConfigError` that names the file, the table and the key. Every quantity also has
its key in SI units (``bank_angle_rad``, ``rate_limit_radps``, ``angle_limit_rad``,
``command_angle_limit_rad``, ``command_rate_limit_radps``, ``fault_offset_rad``, ``yaw_rad``,
``speed_mps``): :func:`dump_plant_config` writes those, and parsing its text gives the same
PlantConfig back.

Keys (unit in the name; where two keys set one quantity, give at most one of them)::

    [vehicle]   mass_kg, yaw_inertia_kgm2, cg_to_front_m, cg_to_rear_m, cg_height_m,
                cornering_stiffness_front_npr, cornering_stiffness_rear_npr   (per TYRE, N/rad)
    [road]      friction, bank_tan | bank_deg   (positive raises the +Y side; gravity pulls to -Y)
    [actuator]  dead_time_s, time_constant_s, rate_limit_degps, angle_limit_deg,
                command_angle_limit_deg, command_rate_limit_degps, command_timeout_s,
                hold_time_s, fault ("none" | "stuck" | "offset"), fault_at_s, fault_offset_deg,
                steer_compliance_radpnm, driver_override_torque_nm
    [sensors]   speed_noise_mps, speed_bias_mps, yaw_rate_noise_radps, yaw_rate_bias_radps,
                lat_accel_noise_mps2, lat_accel_bias_mps2, steer_angle_noise_rad,
                steer_angle_bias_rad, steer_rate_noise_radps, position_noise_m,
                position_bias_x_m, position_bias_y_m, heading_noise_rad, heading_bias_rad,
                dynamics_latency_s, steering_latency_s, pose_latency_s, driver_latency_s, seed
    [initial]   x_m, y_m, yaw_deg | yaw_rad, speed_mps | speed_kmh
    [driver]    engage_at_s, disengage_at_s, speed_mps | speed_kmh (set point of the speed
                hold; default the initial speed), speed_loop_bandwidth_radps
                route_x_m, route_y_m (arrays: the route the driver's hands steer along where
                the EPS does not follow the controller), route_preview_s
    [[driver.events]]   at_s, duration_s, and one of steer_torque_nm, brake = true,
                engage_request = false; brake_decel_mps2 (:mod:`plant_emulator.driver`)
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import tomli_w

from plant_emulator.actuator import ActuatorFaultMode, ActuatorParams
from plant_emulator.driver import DriverEvent, DriverParams
from plant_emulator.sensors import SensorParams
from plant_emulator.value_checks import require_finite
from plant_emulator.vehicle import (
    MIN_SLIP_SPEED_MPS,
    RoadParams,
    SpeedHoldParams,
    VehicleParams,
)

PLANT_TABLES = ("vehicle", "road", "actuator", "sensors", "initial", "driver")


class PlantConfigError(ValueError):
    """A plant table of a scenario holds a bad value; the message names table and key."""


@dataclass(frozen=True)
class InitialState:
    """Pose in the road-plane frame [m, rad] and longitudinal speed [m/s] at t = 0."""

    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = 0.0
    speed_mps: float = 60.0 / 3.6

    def __post_init__(self) -> None:
        require_finite(self, ("x_m", "y_m", "yaw_rad", "speed_mps"))
        if self.speed_mps < MIN_SLIP_SPEED_MPS:
            raise ValueError(f"InitialState.speed_mps must be >= {MIN_SLIP_SPEED_MPS} m/s (the "
                             f"model's validity), got {self.speed_mps!r}")


@dataclass(frozen=True)
class PlantConfig:
    """Everything the plant emulator needs for one run.

    ``step_s`` is the integration step [s] (fixed RK4 step and actuator update); every frame's
    cycle time and every latency is a whole number of steps. ``truth_period_s`` is the interval of
    the ground-truth samples the node records for the side channel.
    """

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    road: RoadParams = field(default_factory=RoadParams)
    actuator: ActuatorParams = field(default_factory=ActuatorParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    initial: InitialState = field(default_factory=InitialState)
    driver: DriverParams = field(default_factory=DriverParams)
    step_s: float = 0.001
    truth_period_s: float = 0.01

    def __post_init__(self) -> None:
        if not (math.isfinite(self.step_s) and 0.0 < self.step_s <= 0.005):
            raise ValueError(f"PlantConfig.step_s must be in (0, 0.005] s, got {self.step_s!r}")
        ticks = self.truth_period_s / self.step_s
        if not math.isfinite(ticks) or ticks < 1.0 or abs(ticks - round(ticks)) > 1e-6:
            raise ValueError(f"PlantConfig.truth_period_s must be a whole number (>= 1) of "
                             f"steps of {self.step_s} s, got {self.truth_period_s!r}")

    @property
    def speed_hold(self) -> SpeedHoldParams:
        setpoint = self.driver.speed_mps if self.driver.speed_mps is not None \
            else self.initial.speed_mps
        return SpeedHoldParams(setpoint_mps=setpoint,
                               bandwidth_radps=self.driver.speed_loop_bandwidth_radps)


def _identity(v: float) -> float:
    return v


@dataclass(frozen=True)
class _Key:
    """One TOML key: the field it sets, its range (in the key's unit) and the conversion to SI."""

    name: str
    field: str
    lo: float
    hi: float
    to_si: Callable[[float], float] = _identity
    lo_open: bool = False
    kind: str = "float"  # "float", "floats" (an array), "int", "bool" or "fault"


def _k(name: str, lo: float, hi: float, *, fld: str | None = None,
       to_si: Callable[[float], float] = _identity, lo_open: bool = False,
       kind: str = "float") -> _Key:
    return _Key(name, fld or name, lo, hi, to_si, lo_open, kind)


_TABLES: dict[str, tuple[_Key, ...]] = {
    "vehicle": (
        _k("mass_kg", 100.0, 50000.0),
        _k("yaw_inertia_kgm2", 10.0, 1e6),
        _k("cg_to_front_m", 0.1, 10.0),
        _k("cg_to_rear_m", 0.1, 10.0),
        _k("cg_height_m", 0.0, 3.0),
        _k("cornering_stiffness_front_npr", 0.0, 1e6, lo_open=True),
        _k("cornering_stiffness_rear_npr", 0.0, 1e6, lo_open=True),
    ),
    "road": (
        _k("friction", 0.0, 2.0, lo_open=True),
        _k("bank_tan", -0.5, 0.5, fld="bank_angle_rad", to_si=math.atan),
        _k("bank_deg", -25.0, 25.0, fld="bank_angle_rad", to_si=math.radians),
        _k("bank_angle_rad", math.atan(-0.5), math.atan(0.5)),
    ),
    "actuator": (
        _k("dead_time_s", 0.0, 1.0),
        _k("time_constant_s", 0.0, 2.0),
        _k("rate_limit_degps", 0.0, 1000.0, fld="rate_limit_radps", to_si=math.radians,
           lo_open=True),
        _k("angle_limit_deg", 0.0, 45.0, fld="angle_limit_rad", to_si=math.radians,
           lo_open=True),
        _k("command_angle_limit_deg", 0.0, 45.0, fld="command_angle_limit_rad",
           to_si=math.radians, lo_open=True),
        _k("command_rate_limit_degps", 0.0, 1000.0, fld="command_rate_limit_radps",
           to_si=math.radians, lo_open=True),
        _k("command_timeout_s", 0.02, 10.0),
        _k("hold_time_s", 0.0, 60.0),
        _k("fault", 0.0, 0.0, kind="fault"),
        _k("fault_at_s", 0.0, 1e6),
        _k("fault_offset_deg", -25.0, 25.0, fld="fault_offset_rad", to_si=math.radians),
        # the same quantities in SI, as dump_plant_config writes them
        _k("rate_limit_radps", 0.0, math.radians(1000.0), lo_open=True),
        _k("angle_limit_rad", 0.0, math.radians(45.0), lo_open=True),
        _k("command_angle_limit_rad", 0.0, math.radians(45.0), lo_open=True),
        _k("command_rate_limit_radps", 0.0, math.radians(1000.0), lo_open=True),
        _k("fault_offset_rad", math.radians(-25.0), math.radians(25.0)),
        _k("steer_compliance_radpnm", 0.0, 0.1),
        _k("driver_override_torque_nm", 0.0, 30.0, lo_open=True),
    ),
    "sensors": (
        _k("speed_noise_mps", 0.0, 10.0),
        _k("speed_bias_mps", -10.0, 10.0),
        _k("yaw_rate_noise_radps", 0.0, 1.0),
        _k("yaw_rate_bias_radps", -1.0, 1.0),
        _k("lat_accel_noise_mps2", 0.0, 10.0),
        _k("lat_accel_bias_mps2", -10.0, 10.0),
        _k("steer_angle_noise_rad", 0.0, 0.1),
        _k("steer_angle_bias_rad", -0.1, 0.1),
        _k("steer_rate_noise_radps", 0.0, 1.0),
        _k("position_noise_m", 0.0, 2.55),
        _k("position_bias_x_m", -100.0, 100.0),
        _k("position_bias_y_m", -100.0, 100.0),
        _k("heading_noise_rad", 0.0, 0.051),
        _k("heading_bias_rad", -0.5, 0.5),
        _k("dynamics_latency_s", 0.0, 0.5),
        _k("steering_latency_s", 0.0, 0.5),
        _k("pose_latency_s", 0.0, 0.5),
        _k("driver_latency_s", 0.0, 0.5),
        _k("seed", 0.0, float(2**63 - 1), kind="int"),
    ),
    "initial": (
        _k("x_m", -80000.0, 80000.0),
        _k("y_m", -80000.0, 80000.0),
        _k("yaw_deg", -360.0, 360.0, fld="yaw_rad", to_si=math.radians),
        _k("yaw_rad", -2.0 * math.pi, 2.0 * math.pi),
        _k("speed_mps", 1.0, 100.0),
        _k("speed_kmh", 3.6, 360.0, fld="speed_mps", to_si=lambda v: v / 3.6),
    ),
    "driver": (
        _k("engage_at_s", 0.0, 1e6),
        _k("disengage_at_s", 0.0, 1e6),
        _k("speed_mps", 1.0, 100.0),
        _k("speed_kmh", 3.6, 360.0, fld="speed_mps", to_si=lambda v: v / 3.6),
        _k("speed_loop_bandwidth_radps", 0.0, 20.0, lo_open=True),
        _k("route_x_m", -80000.0, 80000.0, kind="floats"),
        _k("route_y_m", -80000.0, 80000.0, kind="floats"),
        _k("route_preview_s", 0.1, 10.0),
    ),
    "driver.events": (
        _k("at_s", 0.0, 1e6),
        _k("duration_s", 0.0, 1e6, lo_open=True),
        _k("steer_torque_nm", -30.0, 30.0),
        _k("brake", 0.0, 0.0, kind="bool"),
        _k("engage_request", 0.0, 0.0, kind="bool"),
        _k("brake_decel_mps2", 0.0, 15.0, lo_open=True),
    ),
}

#: at most this many driver events in a scenario (each is looked at every plant step)
MAX_DRIVER_EVENTS = 100
#: at most this many points in an array key (a route of 100 km at 1 m)
MAX_ARRAY_POINTS = 100_000


def _where(source: str, table: str, key: str | None = None) -> str:
    return f"{source}: [{table}]" + (f" {key}" if key else "")


def _number(value: Any, key: _Key, where: str) -> float:
    if key.kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise PlantConfigError(f"{where} = {value!r}: must be an integer")
    elif isinstance(value, bool) or not isinstance(value, int | float):
        raise PlantConfigError(f"{where} = {value!r}: must be a number")
    try:
        v = float(value)
    except OverflowError:  # an integer past the floats (tomllib reads integers of any size)
        v = math.inf if value > 0 else -math.inf
    if not math.isfinite(v) and isinstance(value, float):
        raise PlantConfigError(f"{where} = {value!r}: must be finite")
    low_ok = v > key.lo if key.lo_open else v >= key.lo
    if not (low_ok and v <= key.hi):
        bracket = "(" if key.lo_open else "["
        raise PlantConfigError(f"{where} = {value!r}: must be within {bracket}{key.lo:g}, "
                               f"{key.hi:g}]")
    return v


def _parse_table(source: str, table: str, raw: Any, label: str | None = None) -> dict[str, Any]:
    """The dataclass field values that a table sets, in SI units; ``label`` names the table in
    messages (default: ``table``)."""
    keys = {k.name: k for k in _TABLES[table]}
    table = label or table
    if not isinstance(raw, Mapping):
        raise PlantConfigError(f"{_where(source, table)} must be a table, got {raw!r}")
    out: dict[str, Any] = {}
    set_by: dict[str, str] = {}
    for name, value in raw.items():
        key = keys.get(name)
        if key is None:
            allowed = ", ".join(keys)
            raise PlantConfigError(f"{_where(source, table, name)}: unknown key "
                                   f"(allowed: {allowed})")
        if key.field in set_by:
            raise PlantConfigError(f"{_where(source, table, name)}: give only one of "
                                   f"{set_by[key.field]} and {name}")
        set_by[key.field] = name
        where = _where(source, table, name)
        if key.kind == "floats":
            if not isinstance(value, list) or not 2 <= len(value) <= MAX_ARRAY_POINTS:
                raise PlantConfigError(f"{where}: must be an array of 2 to {MAX_ARRAY_POINTS} "
                                       f"numbers")
            out[key.field] = tuple(key.to_si(_number(v, key, f"{where}[{i}]"))
                                   for i, v in enumerate(value))
        elif key.kind == "bool":
            if not isinstance(value, bool):
                raise PlantConfigError(f"{where} = {value!r}: must be true or false")
            out[key.field] = value
        elif key.kind == "fault":
            choices = [m.value for m in ActuatorFaultMode]
            if not isinstance(value, str) or value not in choices:
                raise PlantConfigError(f"{where} = {value!r}: must be one of {choices}")
            out[key.field] = ActuatorFaultMode(value)
        elif key.kind == "int":
            _number(value, key, where)
            out[key.field] = value  # an int as given: a float would round a large seed
        else:
            out[key.field] = key.to_si(_number(value, key, where))
    return out


def _parse_events(source: str, raw: Any) -> tuple[DriverEvent, ...]:
    """``[[driver.events]]``: an array of tables, each one :class:`DriverEvent`."""
    if not isinstance(raw, list) or not all(isinstance(e, Mapping) for e in raw):
        raise PlantConfigError(f"{_where(source, 'driver', 'events')} must be an array of "
                               f"tables ([[driver.events]]), got {raw!r}")
    if len(raw) > MAX_DRIVER_EVENTS:
        raise PlantConfigError(f"{_where(source, 'driver', 'events')}: {len(raw)} events, "
                               f"at most {MAX_DRIVER_EVENTS}")
    events = []
    for i, table in enumerate(raw):
        name = f"driver.events[{i}]"
        for required in ("at_s", "duration_s"):
            if required not in table:
                raise PlantConfigError(f"{_where(source, name, required)}: missing")
        values = _parse_table(source, "driver.events", table, label=name)
        try:
            events.append(DriverEvent(**values))
        except ValueError as exc:
            raise PlantConfigError(f"{_where(source, name)}: {exc}") from exc
    return tuple(events)


def plant_config_from_dict(doc: Mapping[str, Any], source: str = "scenario",
                           base: PlantConfig | None = None) -> PlantConfig:
    """The PlantConfig of an already-parsed TOML document (other tables are ignored).

    ``source`` names the document in error messages (a file name); ``base`` supplies the values
    a table leaves out (default: :class:`PlantConfig`'s defaults).
    """
    if not isinstance(doc, Mapping):
        raise PlantConfigError(f"{source}: the scenario must be a TOML table, got {doc!r}")
    cfg = base or PlantConfig()
    tables = dict(doc)
    events = None
    if isinstance(tables.get("driver"), Mapping) and "events" in tables["driver"]:
        tables["driver"] = dict(tables["driver"])
        events = _parse_events(source, tables["driver"].pop("events"))
    parsed = {t: _parse_table(source, t, tables[t]) for t in PLANT_TABLES if t in tables}
    if events is not None:
        parsed["driver"]["events"] = events

    def build(table: str, current: Any) -> Any:
        values = parsed.get(table)
        if not values:
            return current
        try:
            return replace(current, **values)
        except ValueError as exc:  # a cross-field check of the dataclass itself
            raise PlantConfigError(f"{_where(source, table)}: {exc}") from exc

    vehicle = build("vehicle", cfg.vehicle)
    road = build("road", cfg.road)
    actuator = build("actuator", cfg.actuator)
    sensors = build("sensors", cfg.sensors)
    initial = build("initial", cfg.initial)
    driver = build("driver", cfg.driver)
    if driver.disengage_at_s is not None and driver.disengage_at_s <= driver.engage_at_s:
        raise PlantConfigError(f"{_where(source, 'driver', 'disengage_at_s')} = "
                               f"{driver.disengage_at_s!r}: must be after engage_at_s "
                               f"({driver.engage_at_s!r})")
    return replace(cfg, vehicle=vehicle, road=road, actuator=actuator, sensors=sensors,
                   initial=initial, driver=driver)


def dump_plant_config(config: PlantConfig) -> str:
    """The plant tables of ``config`` as TOML, every value in its SI key: what
    :func:`plant_config_from_dict` (and :func:`load_plant_config`) reads back as ``config``
    (its ``step_s`` and ``truth_period_s`` are not in the tables)."""
    doc: dict[str, Any] = {}
    for table in PLANT_TABLES:
        params = getattr(config, table)
        out: dict[str, Any] = {}
        for key in _TABLES[table]:
            if key.name != key.field:
                continue  # an alias in other units: its SI key says the same
            value = getattr(params, key.field)
            if value is None:
                continue
            if key.kind == "fault":
                value = value.value
            elif key.kind == "floats":
                if not value:
                    continue
                value = list(value)
            out[key.name] = value
        if table == "driver" and params.events:
            out["events"] = [_event_table(e) for e in params.events]
        doc[table] = out
    return tomli_w.dumps(doc)


def _event_table(event: DriverEvent) -> dict[str, Any]:
    table: dict[str, Any] = {"at_s": event.at_s, "duration_s": event.duration_s}
    if event.brake:
        table.update(brake=True, brake_decel_mps2=event.brake_decel_mps2)
    elif not event.engage_request:
        table["engage_request"] = False
    else:
        table["steer_torque_nm"] = event.steer_torque_nm
    return table


def load_plant_config(path: str | Path) -> PlantConfig:
    """Read a scenario TOML file and return its plant configuration."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            doc = tomllib.load(fh)
    except OSError as exc:
        raise PlantConfigError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise PlantConfigError(f"{p}: not valid TOML: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise PlantConfigError(f"{p}: not UTF-8 text: {exc.reason} at byte {exc.start}") \
            from None
    except RecursionError:  # tomllib parses nested arrays and tables recursively
        raise PlantConfigError(f"{p}: not valid TOML: arrays or tables nested too deep") \
            from None
    return plant_config_from_dict(doc, source=str(p))
