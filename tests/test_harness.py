"""The HIL harness end to end: scenarios run in lockstep on the bus, recorded and judged."""

from __future__ import annotations

import itertools
import math
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import can
import pytest

from dbc.codec import Decoded, Receiver, load_database
from hil.harness import RunSpec, run_lockstep, truth_arrays
from hil.mcap_reader import iter_frames, iter_messages
from hil.report import run_metrics
from hil.scenario import PAPER_MATRIX, ScenarioError, available, load_scenario, scenario_from_dict

pytestmark = [pytest.mark.bus, pytest.mark.timeout(120)]
DB = load_database()

ENV = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}


@pytest.mark.parametrize("name", PAPER_MATRIX)
def test_short_lockstep_run_respects_the_limits_and_stays_on_the_road(name: str, tmp_path: Path):
    scenario = replace(load_scenario(name), duration_s=6.0)
    data = run_lockstep(scenario, RunSpec("robust"), tmp_path)
    # every command frame as recorded, decoded back with the DBC
    rx = Receiver(DB)
    angles = []
    for msg in can.LogReader(str(data.recording)):
        if msg.arbitration_id == DB.spec("SteeringCommand").frame_id:
            d = rx.check(msg)
            assert isinstance(d, Decoded), d
            angles.append(d.values["SteerAngleCmd"])
    assert len(angles) == round(6.0 / 0.02) + 1
    assert max(abs(a) for a in angles) <= math.radians(25.0)
    step = math.radians(15.0) * 0.02
    assert all(abs(b - a) <= step + 1e-12 for a, b in itertools.pairwise(angles))
    truth = truth_arrays(data)
    assert abs(truth["e_y_m"]).max() < 1.75, "left the 3.5 m lane"
    assert data.frames_recorded == data.frames_sent


def test_report_counts_every_frame_and_checks_limits_from_the_recording(tmp_path: Path):
    scenario = replace(load_scenario("paper_80kph_mu06_nominal"), duration_s=2.0)
    data = run_lockstep(scenario, RunSpec("conventional"), tmp_path)
    m = run_metrics(data, DB)
    assert m["frames_recorded"] == m["frames_sent"] == data.frames_sent
    assert m["command_frames"] == 101
    assert m["steering_limits_respected"]
    assert 5.0 < m["bus_load_percent"] < 20.0
    assert m["rejected_by_controller"] == {} and m["rejected_by_plant"] == {}


def test_lockstep_runs_repeat_frame_for_frame(tmp_path: Path):
    scenario = replace(load_scenario("paper_60kph_mu04_bank"), duration_s=1.5)
    a = run_lockstep(scenario, RunSpec("robust"), tmp_path / "a")
    b = run_lockstep(scenario, RunSpec("robust"), tmp_path / "b")
    # ControllerStatus carries the solver's wall-clock time; every other frame must repeat
    status = DB.spec("ControllerStatus").frame_id

    def frames(run):
        return [(m.timestamp, m.arbitration_id, bytes(m.data))
                for m in iter_frames(run.recording) if m.arbitration_id != status]

    fa, fb = frames(a), frames(b)
    assert fa == fb and len(fa) > 100


def test_the_frames_kept_without_a_recording_are_the_ones_a_recorder_hears(tmp_path: Path):
    """Without a recorder the run keeps the frames the nodes took off the bus: the same frames,
    in the same order and with the same stamps, as a recorder's bus hears, a third sender's and
    a duplicated one's included (ControllerStatus and ControllerInfo carry the solver's wall
    time and differ)."""
    from hil.faults import parse_faults

    base = replace(load_scenario("check_step_1m_60kph"), duration_s=1.5)
    faults = parse_faults([
        {"kind": "duplicate", "messages": ["PoseHeading"], "at_s": 0.5, "duration_s": 0.2},
        {"kind": "forge", "value": 10.0, "at_s": 0.8, "duration_s": 0.2},
        {"kind": "babble", "frame_id": 2047, "value": 500.0, "at_s": 1.0, "duration_s": 0.1}],
        DB, "t")
    scenario = replace(base, faults=faults)
    kept = run_lockstep(scenario, RunSpec("robust"))
    recorded = run_lockstep(scenario, RunSpec("robust"), tmp_path)
    wall = {DB.spec("ControllerStatus").frame_id, DB.spec("ControllerInfo").frame_id}

    def frames(messages):
        return [(round(m.timestamp, 9), m.arbitration_id,
                 b"" if m.arbitration_id in wall else bytes(m.data)) for m in messages]

    assert frames(kept.frames) == frames(iter_frames(recorded.recording))
    assert len(kept.frames) > 500


def test_a_lockstep_recording_carries_the_day_it_was_made(tmp_path: Path):
    """The lockstep clock starts at 0 s; the recording's log times are that clock plus the
    run's wall-clock start, so that python-can (and a log converted from it) reads real times,
    while the harness's readers read the run's own clock back."""
    scenario = replace(load_scenario("paper_60kph_mu04_nominal"), duration_s=0.5)
    before = time.time()
    run = run_lockstep(scenario, RunSpec("robust"), tmp_path)
    after = time.time()
    recorded = list(can.LogReader(str(run.recording)))
    on_run_clock = list(iter_frames(run.recording))
    assert len(recorded) == len(on_run_clock) > 50
    assert on_run_clock[0].timestamp == 0.0
    assert before - 0.001 <= recorded[0].timestamp <= after
    origin = recorded[0].timestamp - on_run_clock[0].timestamp
    assert all(abs(r.timestamp - origin - m.timestamp) < 1e-6
               for r, m in zip(recorded, on_run_clock, strict=True))
    # the truth and the internals on the same clock as the frames
    truth = [m for m in iter_messages(run.recording, ("/plant/truth",))]
    assert truth[0].log_time_ns * 1e-9 == pytest.approx(truth[0].data["time_s"], abs=1e-9)
    asc = tmp_path / "traffic.asc"
    subprocess.run([sys.executable, "-m", "can.logconvert", str(run.recording), str(asc)],
                   check=True, capture_output=True, timeout=60, env=ENV)
    block = next(line for line in asc.read_text().splitlines()
                 if line.startswith("Begin Triggerblock"))
    assert time.strftime("%b %d", time.localtime(before)) in block


def test_every_packaged_scenario_loads_and_reports_its_reference_demand():
    names = available()
    assert set(PAPER_MATRIX) <= set(names)
    for name in names:
        s = load_scenario(name)
        assert s.peak_demand_mps2 > 0.0
    # the paper's lane change stays near 0.4 g at 80 km/h; the stress path demands far more
    assert load_scenario("paper_80kph_mu06_nominal").peak_demand_mps2 == pytest.approx(3.95,
                                                                                      abs=0.05)
    assert load_scenario("stress_falcone_tanh_60kph_mu04").peak_demand_mps2 > 0.4 * 9.81 * 1.5


@pytest.mark.parametrize(("doc", "match"), [
    ({"name": "x", "duration_s": 1.0}, "path"),
    ({"name": "x", "duration_s": -1.0, "path": {"kind": "circle"}}, "duration_s"),
    ({"name": "x", "duration_s": 1.0, "path": {"kind": "spiral"}}, "kind"),
    ({"name": "x", "duration_s": 1.0, "path": {"kind": "circle", "radius_m": 50.0,
                                               "length_m": 100.0}, "road": {"friction": -1}},
     "friction"),
    ({"name": "x", "duration_s": 1.0, "bogus": 1, "path": {"kind": "circle"}}, "bogus"),
])
def test_bad_scenarios_are_refused_naming_the_field(doc: dict, match: str):
    with pytest.raises(ScenarioError, match=match):
        scenario_from_dict(doc, source="test.toml")


def test_the_driver_takes_over_three_ways_and_the_controller_lets_go_each_time(tmp_path: Path):
    """driver_takeover_60kph in lockstep: a firm hand (2 N m, under the EPS's own 3 N m), the
    brake, and a hard pull past the EPS's threshold, each while the controller steers. The
    report finds all three on the recording; each is released within the hold time and one
    DriverRequest period plus a cycle (the brake and the EPS's override within a cycle of being
    seen), the EPS refuses nothing (the controller let go first, or at once), the controller
    engages again after each new engage edge, and the commands keep to the limits throughout."""
    data = run_lockstep(load_scenario("driver_takeover_60kph"), RunSpec("robust"), tmp_path)
    m = run_metrics(data)
    node = data.setup.node
    overrides = m["driver_overrides"]
    assert [o["action"] for o in overrides] == ["steer_torque", "brake", "steer_torque"]
    assert [round(o["at_s"], 2) for o in overrides] == [3.0, 6.0, 9.0]
    torque, brake, pull = (o["released_after_s"] for o in overrides)
    assert node.driver_torque_time_s <= torque <= node.driver_torque_time_s + 0.05 + 0.02 + 1e-9
    assert brake <= 0.02 and pull <= 0.02
    assert m["driver_overrides_not_released"] == 0
    assert m["rejected_by_plant"] == {}
    assert m["steering_limits_respected"]
    modes = [c.mode.name for c in data.cycles]
    changes = [a for a, _ in itertools.groupby(modes)]
    assert changes[-6:] == ["ACTIVE", "STANDBY", "ACTIVE", "STANDBY", "ACTIVE", "STANDBY"]
    reasons = [c.reason.name for c in data.cycles if c.mode.name == "STANDBY"]
    assert {"DRIVER_TORQUE", "DRIVER_BRAKE"} <= set(reasons)


def test_a_shadow_run_never_steers_and_compares_the_plan_with_the_driver(tmp_path: Path):
    """hil run --shadow in lockstep: the driver never engages and steers along the path; the
    controller solves every cycle in SHADOW, no SteeringCommand on the recording is enabled,
    the EPS never follows it, and the report compares the plan with the driver's wheel."""
    scenario = replace(load_scenario("paper_60kph_mu04_nominal"), duration_s=8.0)
    data = run_lockstep(scenario, RunSpec("robust", shadow=True), tmp_path)
    m = run_metrics(data)
    assert m["label"] == "tubesteer-robust-probabilistic-shadow"
    assert m["enabled_command_frames"] == 0 and m["command_frames"] >= 399
    assert {s.actuator_state for s in data.truth} == {0}  # Off: the driver's hands only
    assert m["modes"]["SHADOW"] >= 0.95 * len(data.cycles)
    assert all(c.mpc is not None for c in data.cycles if c.mode.name == "SHADOW")
    shadow = m["shadow"]
    assert shadow["cycles"] == m["modes"]["SHADOW"]
    assert 0.0 < shadow["rms_difference_deg"] <= shadow["max_difference_deg"] < 5.0
    # the driver's own tracking (judged on the path, not engaged), on the road
    assert 0.05 < m["max_abs_e_y_m"] < 1.0
    assert m["rejected_by_plant"] == {}
    assert run_metrics(run_lockstep(scenario, RunSpec("robust"), None))["shadow"] is None


def test_the_recording_says_which_controller_was_on_the_bus(tmp_path: Path):
    """The first ControllerInfo frame becomes the recording's controller_info metadata."""
    from mcap.reader import make_reader

    from controller.node.identity import config_hash, dbc_hash, package_version

    scenario = replace(load_scenario("check_step_1m_60kph"), duration_s=1.5)
    data = run_lockstep(scenario, RunSpec("robust"), tmp_path)
    with open(data.recording, "rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    info = meta["ControllerInfo"]
    assert info == {"version": package_version(), "profile": "tubesteer", "shadow": "false",
                    "dbc_hash": dbc_hash()[:4], "config_hash": config_hash(data.setup)[:4]}


def test_a_design_memo_builds_each_speed_point_once_and_the_runs_are_the_same(tmp_path: Path):
    """A campaign worker's memo: the second run of a configuration builds nothing and gives
    the same metrics; another configuration builds its own."""
    from hil.harness import DesignMemo

    scenario = replace(load_scenario("paper_60kph_mu04_nominal"), duration_s=2.0)
    memo = DesignMemo()
    first = run_metrics(run_lockstep(scenario, RunSpec("robust"), designs=memo))
    assert (memo.built, memo.reused) == (1, 0)
    again = run_metrics(run_lockstep(scenario, RunSpec("robust"), designs=memo))
    assert (memo.built, memo.reused) == (1, 1)
    plain = run_metrics(run_lockstep(scenario, RunSpec("robust")))
    assert first["max_abs_e_y_m"] == again["max_abs_e_y_m"] == plain["max_abs_e_y_m"]
    run_lockstep(scenario, RunSpec("conventional"), designs=memo)
    assert memo.built == 2
