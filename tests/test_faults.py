"""Faults on the bus (hil.faults) frame by frame, and the fault matrix (hil.fault_matrix): every
case of the packaged catalogue shows the reaction it states, with no command beyond the limits
and nothing lost by the recorder."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

from dbc.codec import Decoded, Receiver, Rejected, RejectReason, Sender, load_database
from dbc.secoc import SecOcReceiver
from hil.fault_matrix import CatalogueError, load_catalogue, run_matrix
from hil.faults import FaultError, FaultInjector, parse_faults

DB = load_database()
ROOT = Path(__file__).resolve().parents[1]


def dynamics(n: int, t0: float = 0.0) -> list[can.Message]:
    """``n`` VehicleDynamics frames every 10 ms from ``t0``, yaw rate 0.1 rad/s."""
    tx = Sender(DB)
    return [tx.pack("VehicleDynamics", {"VehicleSpeed": 16.0, "YawRate": 0.1, "LatAccel": 1.0},
                    timestamp=t0 + 0.01 * k) for k in range(n)]


def injector(*tables: dict) -> FaultInjector:
    return FaultInjector(parse_faults(list(tables), DB), DB)


def through(inj: FaultInjector, frames: list[can.Message]) -> list[can.Message]:
    """The frames in 20 ms steps, as the harness hands them over."""
    steps: dict[int, list[can.Message]] = {}
    for f in frames:  # the step that ends at or just after the frame
        steps.setdefault(math.ceil(round(f.timestamp / 0.02, 6)), []).append(f)
    out: list[can.Message] = []
    for k in range(0, 200):
        out += inj.plant_frames(steps.get(k, []), 0.02 * k)
    return out


def test_drop_takes_the_frames_in_the_window_off_the_bus_and_count_caps_it() -> None:
    frames = dynamics(100)
    out = through(injector({"kind": "drop", "messages": ["VehicleDynamics"], "at_s": 0.195,
                            "duration_s": 0.1}), frames)
    assert len(out) == 90 and not any(0.195 <= f.timestamp < 0.295 for f in out)
    inj = injector({"kind": "drop", "messages": ["VehicleDynamics"], "at_s": 0.2,
                    "duration_s": 0.5, "count": 3})
    assert len(through(inj, frames)) == 97 and inj.dropped == 3


def test_delay_stamps_the_frames_when_they_arrive() -> None:
    out = through(injector({"kind": "delay", "messages": ["VehicleDynamics"], "value": 0.03,
                            "at_s": 0.2, "duration_s": 0.05}), dynamics(100))
    assert len(out) == 100
    times = [round(f.timestamp, 6) for f in out]
    assert times == sorted(times) and 0.23 in times and 0.2 not in times


def test_corrupt_breaks_the_crc_and_duplicate_repeats_the_counter() -> None:
    rx = Receiver(DB)
    out = through(injector({"kind": "corrupt", "messages": ["VehicleDynamics"], "at_s": 0.095,
                            "duration_s": 0.01}), dynamics(20))
    verdicts = [rx.check(f) for f in out]
    bad = [v for v in verdicts if isinstance(v, Rejected)]
    # one frame lost to its CRC: the next one's counter step of 2 is still within E2E's
    assert [v.reason for v in bad] == [RejectReason.BAD_CRC]
    rx = Receiver(DB)
    out = through(injector({"kind": "duplicate", "messages": ["VehicleDynamics"], "at_s": 0.095,
                            "duration_s": 0.02}), dynamics(20))
    refused = [rx.check(f) for f in out]
    assert len(out) == 22
    assert [v.reason for v in refused if isinstance(v, Rejected)] == \
        [RejectReason.COUNTER_REPEATED] * 2


def test_freeze_and_replay_send_old_bytes_that_the_receiver_refuses() -> None:
    frames = dynamics(100)
    out = through(injector({"kind": "freeze", "messages": ["VehicleDynamics"], "at_s": 0.5,
                            "duration_s": 0.1}), frames)
    frozen = [f for f in out if 0.5 <= f.timestamp < 0.6 - 1e-12]
    assert {bytes(f.data) for f in frozen} == {bytes(frames[49].data)}
    out = through(injector({"kind": "replay", "messages": ["VehicleDynamics"], "value": 0.3,
                            "at_s": 0.5, "duration_s": 0.1}), frames)
    replayed = [f for f in out if 0.5 <= f.timestamp < 0.6 - 1e-12]
    assert [bytes(f.data) for f in replayed] == [bytes(f.data) for f in frames[20:30]]


def test_stuck_and_bias_keep_the_frame_valid_and_change_the_value() -> None:
    rx = Receiver(DB)
    out = through(injector({"kind": "bias", "messages": ["VehicleDynamics"],
                            "signal": "YawRate", "value": 0.05, "at_s": 0.1,
                            "duration_s": 0.1}), dynamics(30))
    decoded = [rx.check(f) for f in out]
    assert all(isinstance(d, Decoded) for d in decoded)
    yaw = {round(f.timestamp, 3): d.values["YawRate"] for f, d in zip(out, decoded, strict=True)}
    assert yaw[0.09] == pytest.approx(0.1) and yaw[0.1] == pytest.approx(0.15)
    assert yaw[0.2] == pytest.approx(0.1)


def test_babble_and_forge_come_from_a_third_sender_in_time_order() -> None:
    inj = injector({"kind": "babble", "value": 1000.0, "at_s": 0.1, "duration_s": 0.1},
                   {"kind": "forge", "value": 5.0, "at_s": 0.1, "duration_s": 0.1})
    frames = []
    for k in range(1, 20):
        step = inj.intruder_frames(0.02 * (k - 1), 0.02 * k)
        assert all(0.02 * (k - 1) < f.timestamp <= 0.02 * k for f in step)
        frames += step
    assert sum(f.arbitration_id == 0x7FF for f in frames) == 100
    forged = [Receiver(DB).check(f) for f in frames if f.arbitration_id == 0x80]
    assert len(forged) == 5 and all(isinstance(d, Decoded) for d in forged[:1])


def test_a_forged_takeover_is_not_reported_as_one() -> None:
    """The report reads the recorded frames as the controller did, with the run's key: the
    forger's DriverRequest frames (3 N m of hand torque) are not the driver's takeovers."""
    from hil.harness import RunSpec, run_lockstep
    from hil.report import run_metrics
    from hil.scenario import load_scenario

    scenario = replace(load_scenario("paper_60kph_mu04_nominal"), duration_s=4.0, faults=(
        parse_faults([{"kind": "forge", "messages": ["DriverRequest"], "value": 3.0,
                       "at_s": 2.0, "duration_s": 1.0}], DB)))
    m = run_metrics(run_lockstep(scenario, RunSpec("robust")))
    assert m["driver_overrides"] == [] and m["steering_limits_respected"]


def test_a_forger_with_the_key_authenticates_its_frames_and_one_without_does_not() -> None:
    key = bytes(16)
    for kind, taken in (("forge", False), ("forge_with_key", True)):
        inj = FaultInjector(parse_faults([{"kind": kind, "value": 5.0, "at_s": 0.0,
                                           "duration_s": 0.1}], DB), DB, key=key)
        rx = Receiver(DB, authentication=SecOcReceiver(key))
        frames = [f for k in range(1, 6) for f in inj.intruder_frames(0.02 * (k - 1), 0.02 * k)]
        results = [rx.check(f) for f in frames]
        commands = [r for f, r in zip(frames, results, strict=True) if f.arbitration_id == 0x80]
        assert len(commands) == 4  # at 0.02 .. 0.08 s
        assert all(isinstance(r, Decoded) is taken for r in commands), (kind, results)


@pytest.mark.parametrize(("table", "words"), [
    ({"kind": "explode", "at_s": 1.0, "duration_s": 1.0}, ["kind", "one of"]),
    ({"kind": "drop", "at_s": 1.0, "duration_s": 1.0}, ["needs messages"]),
    ({"kind": "drop", "messages": ["Nope"], "at_s": 1.0, "duration_s": 1.0}, ["'Nope'"]),
    ({"kind": "stuck", "messages": ["VehicleDynamics"], "signal": "Yaw", "at_s": 1.0,
      "duration_s": 1.0}, ["signal", "YawRate"]),
    ({"kind": "silence", "sender": "Moon", "at_s": 1.0, "duration_s": 1.0}, ["sender"]),
    ({"kind": "babble", "value": 1e6, "at_s": 1.0, "duration_s": 1.0}, ["value"]),
    ({"kind": "forge", "messages": ["PoseHeading"], "value": 1.0, "at_s": 1.0,
      "duration_s": 1.0}, ["messages", "SteeringCommand, DriverRequest"]),
    ({"kind": "drop", "messages": ["PoseHeading"], "at_s": -1.0, "duration_s": 1.0}, ["at_s"]),
    ({"kind": "drop", "messages": ["PoseHeading"], "at_s": 1.0, "duration_s": 1.0,
      "colour": "red"}, ["unknown keys", "colour"]),
])
def test_a_bad_fault_is_refused_naming_the_key(table: dict, words: list[str]) -> None:
    with pytest.raises(FaultError) as err:
        parse_faults([table], DB, "s.toml")
    assert str(err.value).startswith("s.toml: faults[0]")
    for word in words:
        assert word in str(err.value)


def test_every_case_of_the_catalogue_shows_its_reaction_within_the_limits() -> None:
    """The matrix of ``python -m hil faults``: all pass, no command beyond 25 deg or 15 deg/s,
    nothing lost by the recorder; and the cases do show different reactions (not all the same
    row)."""
    rows = run_matrix(load_catalogue(), workers=2)
    failed = {r["fault"]: r["failed_checks"] for r in rows if r["verdict"] != "pass"}
    assert not failed, failed
    assert all(r["limit_violations"] == 0 and r["recorder_lost_frames"] == 0 for r in rows)
    by_name = {r["fault"]: r for r in rows}
    assert by_name["pose_one_frame_lost"]["modes_seen"] == ["ACTIVE"]
    assert by_name["pose_lost_500ms"]["modes_seen"] == ["ACTIVE", "DEGRADED", "FAULT"]
    assert "ReturnToCentre" in by_name["controller_silent"]["eps_seen"]
    assert by_name["pose_replayed"]["first_reason"] is not None
    # a forger without the key is refused alone; one with it takes the wheel from the controller
    unkeyed, keyed = by_name["forged_steering_command"], by_name[
        "forged_steering_command_with_the_key"]
    assert unkeyed["modes_seen"] == ["ACTIVE"]
    assert unkeyed["plant_rejections"] == {"MAC_FAILED": 50}
    assert keyed["modes_seen"][-1] == "FAULT" and keyed["plant_rejections"]["MAC_FAILED"] > 0
    driver = by_name["forged_driver_request"]
    assert driver["modes_seen"] == ["ACTIVE"] and driver["controller_rejections"] == {
        "mac_failed": 20}


def test_the_gyro_s_faults_show_their_reaction_with_the_paper_profile_too() -> None:
    """The stuck gyro is found by the model-free check whatever the tracking: the case holds it
    until the lane change has turned the car away from the stuck rate, which the paper
    profile's slower tracking takes half a second longer to do; the small bias stays the
    filter's with either."""
    from hil.harness import RunSpec

    catalogue = load_catalogue()
    gyro = replace(catalogue, cases=tuple(c for c in catalogue.cases
                                          if c.name in ("yaw_rate_stuck", "yaw_rate_bias")))
    rows = {r["fault"]: r for r in run_matrix(gyro, RunSpec("robust", profile="paper"),
                                              workers=2)}
    assert {name: r["verdict"] for name, r in rows.items()} == {
        "yaw_rate_stuck": "pass", "yaw_rate_bias": "pass"}, rows
    assert rows["yaw_rate_stuck"]["first_reason"] == "YAW_RATE_IMPLAUSIBLE"


def test_a_bad_catalogue_is_refused_naming_the_case(tmp_path: Path) -> None:
    bad = tmp_path / "c.toml"
    bad.write_text('base = "paper_60kph_mu04_nominal"\nduration_s = 5.0\n'
                   '[[case]]\nname = "x"\nmodes = ["SLEEPING"]\n'
                   'faults = [{ kind = "drop", messages = ["PoseHeading"], at_s = 1.0, '
                   'duration_s = 0.1 }]\n')
    with pytest.raises(CatalogueError, match=r"case\[0\] \(x\).*'SLEEPING' is not a mode"):
        load_catalogue(bad)


def test_hil_faults_writes_the_matrix_and_exits_1_when_a_case_fails(tmp_path: Path) -> None:
    """One case that passes and one whose stated reaction is wrong (a 20 ms pose gap does not
    fault): exit 1, and faults.md and faults.json say which."""
    cat = tmp_path / "c.toml"
    cat.write_text('base = "check_step_1m_60kph"\nduration_s = 2.0\n'
                   '[[case]]\nname = "ok"\nforbid = ["FAULT"]\n'
                   'faults = [{ kind = "drop", messages = ["PoseHeading"], at_s = 1.0, '
                   'duration_s = 0.02 }]\n'
                   '[[case]]\nname = "wrong"\nmodes = ["FAULT"]\n'
                   'faults = [{ kind = "drop", messages = ["PoseHeading"], at_s = 1.0, '
                   'duration_s = 0.02 }]\n')
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "hil", "faults", "--catalogue", str(cat),
                        "--out", str(out), "--workers", "2"], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert r.returncode == 1, r.stderr
    assert "1 of 2 fault cases pass" in r.stdout
    rows = json.loads((out / "faults.json").read_text())
    assert [(x["fault"], x["verdict"]) for x in rows] == [("ok", "pass"), ("wrong", "FAIL")]
    assert "| wrong |" in (out / "faults.md").read_text()
    bad = subprocess.run([sys.executable, "-m", "hil", "faults", "--catalogue",
                          str(tmp_path / "none.toml"), "--out", str(out)],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert bad.returncode == 2 and bad.stderr.startswith("error: --catalogue")


def test_reorder_swaps_what_arrives_keeping_the_arrival_times_and_its_count() -> None:
    frames = dynamics(20)
    inj = injector({"kind": "reorder", "messages": ["VehicleDynamics"], "at_s": 0.105,
                    "duration_s": 0.04, "count": 2})
    out = through(inj, frames)
    times = [f.timestamp for f in out]
    assert times == sorted(times) and len(out) == 20
    # the frames stamped 0.11 and 0.12 (one 20 ms step) carry each other's bytes; the count
    # (2) leaves the next step's pair as it was
    by_time = {round(f.timestamp, 3): bytes(f.data) for f in out}
    assert by_time[0.11] == bytes(frames[12].data) and by_time[0.12] == bytes(frames[11].data)
    assert by_time[0.13] == bytes(frames[13].data) and by_time[0.14] == bytes(frames[14].data)
    assert inj.touched == [2]
    rx = Receiver(DB)
    refused = [rx.check(f) for f in out]
    assert any(isinstance(v, Rejected) for v in refused)  # the later counter, then the earlier


def test_a_pose_latency_step_at_motorway_speed_is_not_a_jump() -> None:
    """Poses 30 ms later than before at 130 km/h: 1.1 m further than the arrival times say.
    The jump check allows the distance covered in pose_jump_latency_s (0.05 s), so the node
    keeps steering; without that allowance it would refuse every pose and fault."""
    import dataclasses
    from itertools import groupby

    from controller.node.params import profile_defaults
    from hil.faults import parse_faults
    from hil.harness import RunSpec, run_lockstep
    from hil.scenario import load_scenario, with_speed, with_values

    base = with_values(load_scenario("check_step_1m_60kph"),
                       {"path.offset_m": 0.2, "path.transition_m": 100.0, "duration_s": 6.0})
    scenario = dataclasses.replace(with_speed(base, 130.0 / 3.6), faults=parse_faults(
        [{"kind": "delay", "messages": ["PosePosition", "PoseHeading"], "value": 0.03,
          "at_s": 3.0, "duration_s": 2.0}], DB))

    def modes_after(setup=None):
        data = run_lockstep(scenario, RunSpec("robust"), setup=setup)
        after = [c.mode.name for c in data.cycles if c.time_s >= 3.0]
        return [m for m, _ in groupby(after)], data.controller_counts.get("pose_jumps", 0)

    assert modes_after() == (["ACTIVE"], 0)
    strict = profile_defaults("tubesteer")
    strict = dataclasses.replace(strict, node=dataclasses.replace(strict.node,
                                                                  pose_jump_latency_s=0.0))
    modes, jumps = modes_after(strict)
    assert jumps > 0 and "FAULT" in modes


@pytest.mark.parametrize("profile", ["tubesteer", "paper"])
def test_controller_faults_leave_the_frames_alone_and_fail_either_profile_s_solver(
        profile: str) -> None:
    from controller.node.core import ControllerCore
    from controller.node.params import profile_defaults
    from hil.controller_faults import ControllerFaults
    from hil.scenario import load_scenario

    faults = parse_faults([{"kind": "solver", "at_s": 0.0, "duration_s": 1.0},
                           {"kind": "non_finite", "at_s": 0.5, "duration_s": 0.02}], DB)
    frames = dynamics(3)
    assert [f.data for f in through(FaultInjector(faults, DB), frames)] == [f.data
                                                                            for f in frames]
    path = load_scenario("paper_60kph_mu04_nominal").path
    core = ControllerCore(path, profile_defaults(profile))
    mpc = core.law.mpc
    inside = ControllerFaults(faults, core)
    inside.before_cycle(0.0)
    if profile == "tubesteer":
        result = mpc.solve(np.zeros(5), np.zeros(mpc.config.horizon + 1), 0.0, 0.0, 15.0)
    else:
        result = mpc.solve(np.zeros(4), 15.0, 0.0, 0.0)
    assert result.fallback and result.status.value == "max_iterations"
    inside.before_cycle(1.0)
    assert not vars(mpc).keys() & {"_backend", "_problem"} and inside.touched == [1, 1]


def test_the_matrix_counts_an_accepted_command_that_moves_faster_than_the_rate_limit() -> None:
    """The EPS's accepted command, sampled every 10 ms as the truth is: a ramp of full steps
    every 20 ms passes, two legal steps that the sampling shows 10 ms apart pass, full steps
    every 10 ms and a jump are counted, and so is an engagement far from the wheel; nothing
    is judged while the EPS does not follow."""
    import dataclasses
    import math

    from controller.law.limiter import SteeringLimits
    from hil.fault_matrix import _limit_violations
    from hil.harness import RunData, RunSpec
    from hil.scenario import load_scenario
    from plant_emulator.eps_states import ActuatorMode
    from plant_emulator.ground_truth import GroundTruth

    names = [f.name for f in dataclasses.fields(GroundTruth)]
    zero = GroundTruth(**{n: (False if n == "engaged" else 0) for n in names})
    step = SteeringLimits().max_rate_radps * 0.02  # 0.3 deg, a full step

    def violations(commands: list[float], engage_at: int = 2, wheel: float = 0.1,
                   state: ActuatorMode = ActuatorMode.ACTIVE) -> int:
        """Truth every 10 ms: READY until sample ``engage_at``, then ``state`` with the
        accepted command of each sample (the wheel at ``wheel``)."""
        truth = [dataclasses.replace(
            zero, time_s=0.01 * i, command_angle_rad=a, steer_angle_loop_rad=wheel,
            actuator_state=state if i >= engage_at else ActuatorMode.READY)
            for i, a in enumerate(commands)]
        return _limit_violations(RunData(load_scenario("paper_60kph_mu04_nominal"), RunSpec(),
                                         truth=truth))

    def hold(angle: float, n: int) -> list[float]:
        return [angle] * n

    ramp = [0.0, 0.0] + [a for k in range(10) for a in hold(0.1 + k * step, 2)]
    assert violations(ramp) == 0  # engaged at the wheel's 0.1 rad, then 15 deg/s
    seen_close = [0.0, 0.0, 0.1, 0.1, 0.1 + step, 0.1 + 2 * step, 0.1 + 2 * step]
    assert violations(seen_close) == 0  # accepted 19.8 ms apart, sampled 10 ms apart
    fast = [0.0, 0.0] + [0.1 + k * step for k in range(20)]  # a full step every 10 ms
    assert violations(fast) >= 1
    jump = [0.0, 0.0, 0.1, 0.1, 0.1 + 3 * step, 0.1 + 3 * step]
    assert violations(jump) == 1
    assert violations([0.0, 0.0, 0.1, 0.1], wheel=0.1 + 1.0) == 1  # engaged 1 rad off
    assert violations(fast, state=ActuatorMode.READY) == 0
    assert violations(hold(math.radians(25.0) + 1e-6, 3)) == 1


def test_hil_faults_runs_every_case_with_the_config_s_controller(tmp_path: Path,
                                                                monkeypatch) -> None:
    """``--config`` reaches the cases (it was read for its profile alone), and a bad
    ``--workers`` is refused naming it."""
    import hil.__main__ as cli
    import hil.fault_matrix

    seen = {}

    def fake(catalogue, spec, on_row=None, *, setup=None, workers=1):
        seen.update(spec=spec, setup=setup, workers=workers)
        return []

    monkeypatch.setattr(hil.fault_matrix, "run_matrix", fake)
    config = tmp_path / "car.toml"
    config.write_text("[vehicle]\nmass_kg = 1650.0\n")
    assert cli.main(["faults", "--out", str(tmp_path / "out"), "--config", str(config),
                     "--workers", "3"]) == 0
    assert seen["setup"].vehicle.mass_kg == 1650.0 and seen["workers"] == 3
    assert seen["spec"].profile == "tubesteer"
    for bad in ("0",):
        r = subprocess.run([sys.executable, "-m", "hil", "faults", "--out",
                            str(tmp_path / "x"), "--workers", bad], capture_output=True,
                           text=True, timeout=60, cwd=ROOT)
        assert r.returncode == 2 and r.stderr.startswith(f"error: --workers {bad}"), r.stderr
