"""The plant tables of a scenario file: defaults, units, and refusals that name the key."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from plant_emulator.actuator import ActuatorFaultMode, ActuatorParams
from plant_emulator.config import (
    PlantConfig,
    PlantConfigError,
    load_plant_config,
    plant_config_from_dict,
)

DEFAULTS_FILE = Path(__file__).resolve().parents[1] / "plant_emulator" / "plant_defaults.toml"


def test_the_defaults_file_is_exactly_the_built_in_defaults():
    assert load_plant_config(DEFAULTS_FILE) == PlantConfig()


def test_empty_document_and_foreign_tables_give_the_defaults():
    assert plant_config_from_dict({}) == PlantConfig()
    assert plant_config_from_dict({"path": {"kind": "dlc"}, "controller": {"x": 1}}) == \
        PlantConfig()


def test_a_paper_scenario_parses_with_units_converted():
    doc = {
        "vehicle": {"mass_kg": 1100},
        "road": {"friction": 0.6, "bank_tan": 0.1},
        "actuator": {"dead_time_s": 0.1, "rate_limit_degps": 20, "fault": "offset",
                     "fault_at_s": 3.0, "fault_offset_deg": 0.5},
        "sensors": {"seed": 42, "pose_latency_s": 0.02},
        "initial": {"speed_kmh": 80, "yaw_deg": 90, "y_m": 1.5},
        "driver": {"engage_at_s": 1.0, "disengage_at_s": 9.0},
    }
    cfg = plant_config_from_dict(doc)
    assert cfg.vehicle.mass_kg == 1100.0
    assert cfg.vehicle.yaw_inertia_kgm2 == 1523.0  # untouched keys keep the default
    assert cfg.road.bank_angle_rad == pytest.approx(math.atan(0.1))
    assert cfg.actuator.rate_limit_radps == pytest.approx(math.radians(20))
    assert cfg.actuator.fault is ActuatorFaultMode.OFFSET
    assert cfg.actuator.fault_offset_rad == pytest.approx(math.radians(0.5))
    assert cfg.sensors.seed == 42 and cfg.sensors.pose_latency_s == 0.02
    assert cfg.initial.speed_mps == pytest.approx(22.2222, rel=1e-4)
    assert cfg.initial.yaw_rad == pytest.approx(math.pi / 2)
    assert cfg.speed_hold.setpoint_mps == cfg.initial.speed_mps
    assert not cfg.driver.engaged(0.99) and cfg.driver.engaged(1.0)
    assert cfg.driver.engaged(8.99) and not cfg.driver.engaged(9.0)


@pytest.mark.parametrize("doc, words", [
    ({"vehicle": {"mass": 1100}}, ["[vehicle] mass", "unknown key", "mass_kg"]),
    ({"vehicle": {"mass_kg": -5}}, ["[vehicle] mass_kg", "within"]),
    ({"vehicle": {"mass_kg": "heavy"}}, ["[vehicle] mass_kg", "must be a number"]),
    ({"vehicle": {"mass_kg": True}}, ["[vehicle] mass_kg", "must be a number"]),
    ({"road": {"friction": float("nan")}}, ["[road] friction", "finite"]),
    ({"road": {"friction": 0}}, ["[road] friction", "(0, 2]"]),
    ({"road": {"bank_tan": 0.1, "bank_deg": 5.7}}, ["[road] bank_deg", "only one of bank_tan"]),
    ({"actuator": {"fault": "broken"}}, ["[actuator] fault", "'stuck'"]),
    ({"actuator": {"command_timeout_s": 0.001}}, ["[actuator] command_timeout_s"]),
    ({"sensors": {"seed": 1.5}}, ["[sensors] seed", "integer"]),
    ({"sensors": {"position_noise_m": 3.0}}, ["[sensors] position_noise_m", "2.55"]),
    ({"initial": {"speed_mps": 0.0}}, ["[initial] speed_mps", "within"]),
    ({"initial": {"speed_mps": 10, "speed_kmh": 36}}, ["[initial] speed_kmh", "only one"]),
    ({"driver": {"engage_at_s": 2.0, "disengage_at_s": 1.0}},
     ["[driver] disengage_at_s", "after engage_at_s"]),
    ({"driver": 3}, ["[driver]", "must be a table"]),
    ({"driver": {"events": {"at_s": 1.0}}}, ["[driver] events", "array of tables"]),
    ({"driver": {"events": [{"duration_s": 1.0, "brake": True}]}},
     ["[driver.events[0]] at_s", "missing"]),
    ({"driver": {"events": [{"at_s": 1.0, "duration_s": 1.0}]}},
     ["[driver.events[0]]", "exactly one action"]),
    ({"driver": {"events": [{"at_s": 1.0, "duration_s": 1.0, "brake": True,
                             "steer_torque_nm": 2.0}]}},
     ["[driver.events[0]]", "exactly one action"]),
    ({"driver": {"events": [{"at_s": 1.0, "duration_s": 1.0, "brake": 1}]}},
     ["[driver.events[0]] brake", "true or false"]),
    ({"driver": {"events": [{"at_s": 1.0, "duration_s": 0.5, "steer_torque_nm": 2.0},
                            {"at_s": 1.0, "duration_s": 0.0, "brake": True}]}},
     ["[driver.events[1]] duration_s", "within (0"]),
    ({"driver": {"events": [{"at_s": 1.0, "duration_s": 1.0, "steer_torque_nm": 40.0}]}},
     ["[driver.events[0]] steer_torque_nm", "within [-30, 30]"]),
    ({"driver": {"events": [{"at_s": 1.0, "duration_s": 1.0, "brake": True,
                             "brake_decel": 3.0}]}},
     ["[driver.events[0]] brake_decel", "unknown key"]),
    ({"driver": {"events": [{"at_s": float(i), "duration_s": 1.0, "brake": True}
                            for i in range(101)]}}, ["[driver] events", "at most 100"]),
    ({"driver": {"route_x_m": [0.0, 1.0], "route_y_m": [0.0]}},
     ["[driver] route_y_m", "array of 2 to"]),
    ({"driver": {"route_x_m": [0.0, 1.0, 2.0], "route_y_m": [0.0, 0.0]}},
     ["[driver]", "one length"]),
    ({"driver": {"route_x_m": [0.0, "a"], "route_y_m": [0.0, 0.0]}},
     ["[driver] route_x_m[1]", "must be a number"]),
    ({"driver": {"route_x_m": [0.0, 9e9], "route_y_m": [0.0, 0.0]}},
     ["[driver] route_x_m[1]", "within"]),
    ({"actuator": {"driver_override_torque_nm": 0.0}},
     ["[actuator] driver_override_torque_nm", "within (0"]),
])
def test_bad_values_are_refused_naming_table_and_key(doc, words):
    with pytest.raises(PlantConfigError) as err:
        plant_config_from_dict(doc, source="s.toml")
    message = str(err.value)
    assert message.startswith("s.toml: ")
    for word in words:
        assert word in message


def test_file_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle]\nmass_kg = = 3\n")
    with pytest.raises(PlantConfigError, match=r"bad\.toml: not valid TOML.*line 2"):
        load_plant_config(bad)
    with pytest.raises(PlantConfigError, match=r"missing\.toml: cannot read"):
        load_plant_config(tmp_path / "missing.toml")
    wrong = tmp_path / "wrong.toml"
    wrong.write_text("[road]\nfriction = 3.0\n")
    with pytest.raises(PlantConfigError, match=r"wrong\.toml: \[road\] friction = 3.0"):
        load_plant_config(wrong)


@pytest.mark.parametrize(("text", "words"), [
    # an integer past the floats (TOML's are 64-bit, tomllib reads any): was an OverflowError
    (b"[vehicle]\nmass_kg = 1" + b"0" * 400 + b"\n", ["[vehicle] mass_kg", "within"]),
    (b"[sensors]\nseed = -1" + b"0" * 400 + b"\n", ["[sensors] seed", "within"]),
    # not UTF-8: was a UnicodeDecodeError
    (b"[vehicle]\nmass_kg = 1412.0  # \xff\xfe\n", ["not UTF-8", "byte 30"]),
    # nested deeper than the parser's recursion: was a RecursionError
    (b"[road]\nfriction = " + b"[" * 5000 + b"]" * 5000 + b"\n", ["not valid TOML", "deep"]),
], ids=["huge-integer", "huge-seed", "not-utf8", "deep-nesting"])
def test_a_file_that_broke_the_parser_is_refused_naming_why(tmp_path, text, words):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(text)
    with pytest.raises(PlantConfigError) as err:
        load_plant_config(bad)
    assert str(err.value).startswith(f"{bad}: ")
    for word in words:
        assert word in str(err.value)


def test_base_config_supplies_what_the_tables_leave_out():
    base = plant_config_from_dict({"road": {"friction": 0.4}})
    cfg = plant_config_from_dict({"vehicle": {"mass_kg": 1100}}, base=base)
    assert cfg.road.friction == 0.4 and cfg.vehicle.mass_kg == 1100


def test_driver_events_parse_into_the_schedule():
    cfg = plant_config_from_dict({"driver": {"engage_at_s": 0.2, "events": [
        {"at_s": 3.0, "duration_s": 0.5, "steer_torque_nm": -2.0},
        {"at_s": 3.2, "duration_s": 0.5, "steer_torque_nm": 0.5},
        {"at_s": 5.0, "duration_s": 0.5, "brake": True, "brake_decel_mps2": 2.0},
        {"at_s": 6.0, "duration_s": 0.3, "engage_request": False}]}})
    d = cfg.driver
    assert len(d.events) == 4 and d.engage_at_s == 0.2
    assert d.steer_torque_nm(3.1) == -2.0 and d.steer_torque_nm(3.3) == -1.5  # overlaps add
    assert d.steer_torque_nm(3.5) == 0.5 and d.steer_torque_nm(3.7) == 0.0
    assert d.brake_decel_mps2(4.99) == 0.0 and d.brake_decel_mps2(5.0) == 2.0
    assert d.brake_decel_mps2(5.5) == 0.0
    assert d.engaged(5.99) and not d.engaged(6.0) and not d.engaged(6.29) and d.engaged(6.3)


def test_a_scenario_whose_driver_steers_along_the_path_gives_the_plant_process_its_route(
        tmp_path):
    """driver_steers = "path" makes the route from the path (hil.scenario); the plant tables a
    real-time plant process reads (hil.realtime.plant_toml) carry it, and parse back to the
    same plant."""
    from hil.realtime import plant_toml
    from hil.scenario import load_scenario, with_values

    scenario = with_values(load_scenario("check_step_1m_60kph"), {"driver_steers": "path"})
    route = scenario.plant.driver
    assert len(route.route_x_m) == len(scenario.path.x_m) >= 2
    assert route.route_y_m[-1] == pytest.approx(1.0)
    file = tmp_path / "plant.toml"
    file.write_text(plant_toml(scenario))
    assert load_plant_config(file) == scenario.plant


def test_every_field_of_every_table_has_its_si_key():
    """So that dump_plant_config writes all of a PlantConfig."""
    from dataclasses import fields

    from plant_emulator.config import _TABLES

    cfg = PlantConfig()
    for table in ("vehicle", "road", "actuator", "sensors", "initial", "driver"):
        si = {k.name for k in _TABLES[table] if k.name == k.field}
        names = {f.name for f in fields(getattr(cfg, table))} - {"events"}
        assert names <= si, (table, names - si)


@pytest.mark.parametrize("name", ["paper_80kph_mu06_bank", "driver_takeover_60kph",
                                  "iso3888_1_planned_60kph_mu1", "check_circle_r100_50kph"])
def test_dump_and_parse_are_inverses(name, tmp_path):
    import tomllib

    from hil.scenario import load_scenario
    from plant_emulator.config import dump_plant_config

    plant = load_scenario(name).plant
    assert plant_config_from_dict(tomllib.loads(dump_plant_config(plant))) == plant
    assert plant_config_from_dict(tomllib.loads(dump_plant_config(PlantConfig()))) == \
        PlantConfig()
    odd = PlantConfig(actuator=ActuatorParams(fault=ActuatorFaultMode.STUCK, fault_at_s=2.0,
                                              rate_limit_radps=0.7, fault_offset_rad=-0.01))
    file = tmp_path / "plant.toml"
    file.write_text(dump_plant_config(odd))
    assert load_plant_config(file) == odd
