"""controller.identify: the actuator's dead time and lag, the car, and the residual box W, from
data."""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from controller.__main__ import main as controller_main
from controller.identify.actuator import fit_actuator, following_segments
from controller.identify.recording import (
    DrivingFrames,
    RecordingError,
    SteeringFrames,
    read_bus,
    read_mcap,
)
from controller.identify.residuals import (
    ResidualSamples,
    box_from_residuals,
    one_step_residuals,
    w_toml,
)
from controller.identify.vehicle import fit_vehicle, stretches
from controller.law.actuator_model import ActuatorModel
from controller.law.model import VehicleParams
from controller.node.params import load_params, parse_params, profile_defaults

REPO = Path(__file__).resolve().parents[1]
SHIPPED_W = REPO / "configs" / "w_default_car.toml"
PLANT_DEAD_TIME_S = 0.08
PLANT_LAG_S = 0.12


def _synthetic_frames(dead_time_s: float, lag_s: float, seed: int = 3) -> SteeringFrames:
    """Commands every 20 ms (disabled for the first second, then rate-limited random steps),
    the wheel through the dead time and lag on a 1 ms grid, measured every 10 ms with noise."""
    rng = np.random.default_rng(seed)
    duration, dt = 8.0, 0.001
    ct = np.arange(0.0, duration, 0.02)
    target = np.repeat(rng.uniform(-0.05, 0.05, ct.size // 25 + 1), 25)[:ct.size]
    cu = np.zeros(ct.size)
    for i in range(1, ct.size):
        cu[i] = cu[i - 1] + np.clip(target[i] - cu[i - 1], -0.005, 0.005)
    enabled = ct >= 1.0
    cu[~enabled] = 0.0
    t = np.arange(0.0, duration, dt)
    delta = np.zeros(t.size)
    a = math.exp(-dt / lag_s)
    for i in range(1, t.size):
        j = np.searchsorted(ct, t[i - 1] - dead_time_s + 1e-9, side="right") - 1
        u = cu[j] if j >= 0 else 0.0
        delta[i] = a * delta[i - 1] + (1.0 - a) * u
    st = np.arange(0.0, duration, 0.01)
    meas = np.interp(st, t, delta) + rng.normal(0.0, 0.0005, st.size)
    return SteeringFrames("synthetic", ct, cu, enabled, st, meas, np.ones(st.size, bool))


def test_actuator_fit_on_synthetic_frames():
    frames = _synthetic_frames(0.08, 0.12)
    segs = following_segments(frames, 0.8)
    assert len(segs) == 1 and segs[0].t0_s >= 1.0
    fit = fit_actuator([frames])
    assert abs(fit.dead_time_s - 0.08) <= 0.004
    assert abs(fit.time_constant_s - 0.12) <= 0.05 * 0.12
    assert fit.rms_rad < 0.0007 < fit.rms_static_rad
    # another actuator: the fit moves with it
    fit2 = fit_actuator([_synthetic_frames(0.03, 0.05, seed=4)])
    assert abs(fit2.dead_time_s - 0.03) <= 0.004
    assert abs(fit2.time_constant_s - 0.05) <= 0.05 * 0.05


def test_actuator_fit_refuses_a_log_without_enabled_commands():
    frames = _synthetic_frames(0.08, 0.12)
    off = SteeringFrames("off", frames.command_t_s, frames.command_rad,
                         np.zeros_like(frames.command_enabled), frames.status_t_s,
                         frames.status_rad, frames.status_active)
    with pytest.raises(ValueError, match="follows"):
        fit_actuator([off])


@pytest.fixture(scope="module")
def emulator_recording(tmp_path_factory) -> Path:
    """6 s of the paper's lane change at 60 km/h with a non-default EPS (80 ms, 120 ms); the
    controller keeps its default belief (50 ms, 80 ms)."""
    from hil.harness import RunSpec, run_lockstep
    from hil.scenario import resolve, scenario_from_dict

    doc = tomllib.loads(resolve("paper_60kph_mu04_nominal").read_text())
    doc["duration_s"] = 6.0
    doc["actuator"] = {"dead_time_s": PLANT_DEAD_TIME_S, "time_constant_s": PLANT_LAG_S}
    out = tmp_path_factory.mktemp("identify")
    text = tomli_w.dumps(doc)  # the recording's scenario metadata: identify-w reads the path there
    run_lockstep(scenario_from_dict(tomllib.loads(text), source="test_identify", text=text),
                 RunSpec(), out)
    return out / "traffic.mcap"


def test_identify_actuator_on_the_emulator(emulator_recording, tmp_path):
    out = tmp_path / "a.toml"
    assert controller_main(["identify-actuator", str(emulator_recording), "--out",
                            str(out)]) == 0
    text = out.read_text()
    assert "identify-actuator" in text.splitlines()[1]
    actuator = parse_params(text).actuator
    assert abs(actuator.dead_time_s - PLANT_DEAD_TIME_S) <= 0.010
    assert abs(actuator.time_constant_s - PLANT_LAG_S) <= 0.10 * PLANT_LAG_S
    # the bus alone: the same frames through python-can's reader plug-in
    assert read_bus(emulator_recording).command_t_s.size > 250


def test_the_actuator_fit_does_not_depend_on_when_a_log_was_made(emulator_recording):
    """A harness recording is read on its run's clock (as the harness reads it), and a log in
    Unix time (a car's) fits as one from 0 s does: its stamps are quantised to a quarter of a
    microsecond there, far below what decides which command is in force."""
    frames = read_bus(emulator_recording)
    assert 0.0 <= frames.command_t_s[0] < 1.0  # the run's clock, not the day it ran
    from_zero = fit_actuator([frames])
    # as a log stores them (integer ns) and a reader gives them back (ns / 1e9)
    command_ns = np.round(frames.command_t_s * 1e9).astype(np.int64)
    status_ns = np.round(frames.status_t_s * 1e9).astype(np.int64)
    for origin_ns in (1_798_065_377_196_000_000, 1_798_065_377_197_000_000,
                      1_798_065_377_203_000_000):
        unix = replace(frames, command_t_s=(command_ns + origin_ns) / 1e9,
                       status_t_s=(status_ns + origin_ns) / 1e9)
        fit = fit_actuator([unix])
        assert fit.dead_time_s == from_zero.dead_time_s
        assert fit.time_constant_s == pytest.approx(from_zero.time_constant_s, rel=1e-4)


def test_box_recovered_from_synthetic_residuals():
    rng = np.random.default_rng(7)
    box = np.array([0.003, 0.02, 0.001, 0.015, 0.0004])
    w = rng.uniform(-box, box, size=(20000, 5))
    for q in (0.99, 1.0):
        found = box_from_residuals(w, q)
        np.testing.assert_allclose(found, box, rtol=0.03)
    # the config file the controller reads
    samples = [ResidualSamples("synthetic", w, np.full(w.shape[0], 20.0))]
    text = w_toml(box_from_residuals(w, 0.99), 0.99, samples, "python -m controller identify-w x",
                  profile_defaults("tubesteer"), "truth")
    assert "20000 samples" in text and "quantile 0.99" in text
    np.testing.assert_allclose(parse_params(text).lookahead.w_halfwidth, box, rtol=0.03)
    with pytest.raises(ValueError):
        box_from_residuals(w, 0.0)


def test_residuals_depend_on_the_actuator_belief(emulator_recording, tmp_path):
    """With the plant's actuator as the model's belief, the wheel row's residual vanishes; with
    the default belief it does not (the dead time aligns the stages)."""
    rec = read_mcap(emulator_recording)
    default = profile_defaults("tubesteer")
    true = replace(default, actuator=ActuatorModel(PLANT_DEAD_TIME_S, PLANT_LAG_S))
    right = one_step_residuals(rec, true, "truth")
    wrong = one_step_residuals(rec, default, "truth")
    assert right.residuals.shape[0] > 150
    box_right = box_from_residuals(right.residuals, 0.99)
    box_wrong = box_from_residuals(wrong.residuals, 0.99)
    assert box_right[4] < 1e-5 < 1e-3 < box_wrong[4]
    assert box_right[0] < 2e-3 and box_right[2] < 2e-3
    est = one_step_residuals(rec, true, "estimate")
    assert est.residuals.shape[0] > 150 and np.all(np.isfinite(est.residuals))


def test_identify_w_command(emulator_recording, tmp_path):
    out = tmp_path / "w.toml"
    assert controller_main(["identify-w", str(emulator_recording), "--out", str(out),
                            "--quantile", "0.95"]) == 0
    text = out.read_text()
    assert "quantile 0.95" in text and "identify-w" in text
    w = parse_params(text).lookahead.w_halfwidth
    assert len(w) == 5 and all(math.isfinite(x) and x > 0.0 for x in w)
    assert controller_main(["identify-w", str(tmp_path / "missing.mcap"), "--out",
                            str(out)]) == 2


def test_shipped_w_is_a_controller_config():
    text = SHIPPED_W.read_text()
    assert "tools.make_w" in text and "identify-w" in text and "quantile" in text
    w = load_params(SHIPPED_W).lookahead.w_halfwidth
    assert len(w) == 5 and all(math.isfinite(x) and x > 0.0 for x in w)


@pytest.mark.parametrize(("args", "flag"), [
    (["identify-w", "--quantile", "0"], "--quantile"),
    (["identify-w", "--quantile", "1.5"], "--quantile"),
    (["identify-w", "--quantile", "nan"], "--quantile"),
    (["identify-actuator", "--max-dead-time", "0"], "--max-dead-time"),
    (["identify-actuator", "--max-dead-time", "2"], "--max-dead-time"),
    (["identify-actuator", "--dead-time-step", "0.5", "--max-dead-time", "0.3"],
     "--dead-time-step"),
    (["identify-actuator", "--dead-time-step", "nan"], "--dead-time-step"),
])
def test_identify_checks_its_arguments_before_the_recordings(tmp_path, capsys, args, flag):
    missing = str(tmp_path / "missing.mcap")
    assert controller_main([args[0], missing, "--out", str(tmp_path / "o.toml"), *args[1:]]) == 2
    err = capsys.readouterr().err
    assert flag in err and "missing" not in err and err.count("\n") == 1, err
    assert not (tmp_path / "o.toml").exists()


def test_identify_w_reads_the_path_the_recording_holds(emulator_recording):
    from controller.identify.residuals import scenario_path
    from hil.scenario import resolve, scenario_from_dict

    rec = read_mcap(emulator_recording)
    assert rec.info.complete and "csv" in rec.metadata["path"]
    doc = tomllib.loads(resolve("paper_60kph_mu04_nominal").read_text())
    expected = scenario_from_dict(doc).path
    np.testing.assert_array_equal(scenario_path(rec).x_m, expected.x_m)
    np.testing.assert_array_equal(scenario_path(rec).y_m, expected.y_m)
    # an older recording, without the path: the scenario's TOML
    old = replace(rec, info=replace(rec.info, metadata={"scenario": rec.metadata["scenario"]}))
    np.testing.assert_array_equal(scenario_path(old).x_m, expected.x_m)


def test_the_rigorous_tube_exists_at_every_scheduled_speed_with_the_shipped_w():
    """Every margin of the rigorous tube (the support of the reachable set of W under the
    ancillary law) below its bound at every grid speed (3-50 m/s): the tube exists across the
    whole schedule (at 40 m/s it leaves 0.4 of the 3.92 m/s^2, at 50 m/s 0.01: a road of
    nearly no curvature); and the tubesteer defaults carry the shipped W."""
    from dataclasses import replace

    from controller.law.lookahead_mpc import design
    from controller.law.mpc_config import TubeKind
    from controller.node.params import profile_defaults

    setup = load_params(SHIPPED_W)
    cfg = replace(setup.lookahead, tube=TubeKind.RIGOROUS)
    for v in cfg.grid.speeds():
        d = design(setup.vehicle, setup.actuator, cfg, float(v))
        assert d.margin_ay.max() < cfg.lateral_acceleration_max_mps2, v
        assert d.margin_angle.max() < 0.1 * cfg.steering_angle_max_rad, v
    shipped = setup.lookahead.w_halfwidth
    default = profile_defaults("tubesteer").lookahead.w_halfwidth
    assert default[:4] == pytest.approx(shipped[:4], rel=2e-3)


def _drive(car: VehicleParams, speed_mps: float, seed: int | None, bank_mps2: float = 0.0,
           steer_noise_rad: float = 0.0005, period_s: float = 0.01) -> DrivingFrames:
    """8 s of a two-tone sine steer at a constant speed on linear tyres, on a bank whose
    gravity in the road plane is ``bank_mps2``, simulated with scipy's adaptive integrator;
    the angle measured every 10 ms, the dynamics every ``period_s``, with the emulator's
    default sensor noise (the angle's ``steer_noise_rad``) unless ``seed`` is None."""
    from scipy.integrate import solve_ivp

    m, iz, lf, lr = car.mass_kg, car.yaw_inertia_kgm2, car.cg_to_front_m, car.cg_to_rear_m
    cf, cr = 2 * car.cornering_stiffness_front_npr, 2 * car.cornering_stiffness_rear_npr

    def steer(t):
        return 0.02 * np.sin(2 * np.pi * 0.5 * t) + 0.01 * np.sin(2 * np.pi * 1.3 * t)

    def forces(t, vy, r):
        return cf * (steer(t) - (vy + lf * r) / speed_mps), cr * (lr * r - vy) / speed_mps

    def rates(t, x):
        fyf, fyr = forces(t, *x)
        return [(fyf + fyr) / m - speed_mps * x[1] + bank_mps2, (lf * fyf - lr * fyr) / iz]

    t = np.arange(0.0, 8.0, 0.01)
    vy, r = solve_ivp(rates, (0.0, 8.0), [0.0, 0.0], t_eval=t, rtol=1e-10, atol=1e-12,
                      max_step=0.001).y
    fyf, fyr = forces(t, vy, r)
    ay, delta = (fyf + fyr) / m, steer(t)
    if seed is not None:
        rng = np.random.default_rng(seed)
        r = r + rng.normal(0.0, 0.001, t.size)
        ay = ay + rng.normal(0.0, 0.05, t.size)
        delta = delta + rng.normal(0.0, steer_noise_rad, t.size)
    # a drive steered by hand: no SteeringCommand frames
    steering = SteeringFrames("drive", np.empty(0), np.empty(0), np.empty(0, bool), t, delta,
                              np.ones(t.size, bool))
    k = round(period_s / 0.01)
    return DrivingFrames("drive", t[::k], np.full(t[::k].size, speed_mps), r[::k], ay[::k],
                         steering)


def test_vehicle_fit_recovers_the_car_of_a_simulated_drive():
    """A car unlike the belief (softer front tyres, stiffer rear, more yaw inertia) from a
    drive at 15 and 25 m/s: exact without noise, within 3 % with the sensors' noise."""
    true = VehicleParams(yaw_inertia_kgm2=1900.0, cornering_stiffness_front_npr=45000.0,
                         cornering_stiffness_rear_npr=125000.0)
    names = ("cornering_stiffness_front_npr", "cornering_stiffness_rear_npr",
             "yaw_inertia_kgm2")
    for seeds, tolerance in (((None, None), 0.002), ((5, 6), 0.03)):
        fit = fit_vehicle([_drive(true, 15.0, seeds[0]), _drive(true, 25.0, seeds[1])],
                          VehicleParams())
        for name in names:
            assert getattr(fit.vehicle, name) == pytest.approx(getattr(true, name),
                                                               rel=tolerance), (seeds, name)
        assert fit.friction > 5.0  # linear tyres: no friction in sight
        assert fit.stretches == 2 and fit.samples == 1600
    held = fit_vehicle([_drive(true, 15.0, None)], VehicleParams(yaw_inertia_kgm2=1900.0),
                       fit_inertia=False)
    assert held.vehicle.yaw_inertia_kgm2 == 1900.0 and set(held.relative_errors) == set(names[:2])


@pytest.mark.parametrize(("bank_mps2", "period_s"), [(0.98, 0.01), (0.0, 0.05)],
                         ids=["bank-0.1", "dynamics-at-20-Hz"])
def test_vehicle_fit_holds_on_a_bank_and_with_slow_dynamics_frames(bank_mps2, period_s):
    """A bank's gravity (which the accelerometer does not feel) and VehicleDynamics frames at
    20 Hz beside SteeringStatus at 100 Hz leave the fit as exact as on a flat road at 100 Hz."""
    true = VehicleParams(cornering_stiffness_front_npr=45000.0)
    drives = [_drive(true, v, None, bank_mps2, period_s=period_s) for v in (15.0, 25.0)]
    fit = fit_vehicle(drives, VehicleParams())
    for name in ("cornering_stiffness_front_npr", "cornering_stiffness_rear_npr",
                 "yaw_inertia_kgm2"):
        assert getattr(fit.vehicle, name) == pytest.approx(getattr(true, name), rel=0.005)


def test_vehicle_fit_smooths_the_measured_angle():
    """The angle drives the model: its sensor's noise (here 2 mrad) biases a fit of the raw
    angle low; smoothed, the stiffnesses stay within 2 %."""
    true = VehicleParams()
    drives = [_drive(true, v, seed, steer_noise_rad=0.002) for v, seed in ((15.0, 7), (25.0, 8))]
    fit = fit_vehicle(drives, VehicleParams(cornering_stiffness_front_npr=45000.0))
    for name in ("cornering_stiffness_front_npr", "cornering_stiffness_rear_npr"):
        assert getattr(fit.vehicle, name) == pytest.approx(getattr(true, name), rel=0.02)


@pytest.mark.parametrize(("change", "match"), [
    ({"yaw": -1.0}, "do not determine"), ({"lat": -1.0}, "does not describe"),
    ({"steer": 15.0}, "does not describe")], ids=["yaw-sign", "lat-sign", "steering-wheel"])
def test_vehicle_fit_refuses_signals_the_model_does_not_take(change, match):
    """A flipped sign, or the steering wheel's angle for the road wheel's, is refused rather
    than read as a car."""
    drive = _drive(VehicleParams(), 20.0, 3)
    steering = replace(drive.steering,
                       status_rad=drive.steering.status_rad * change.get("steer", 1.0))
    wrong = replace(drive, yaw_rate_radps=drive.yaw_rate_radps * change.get("yaw", 1.0),
                    lat_accel_mps2=drive.lat_accel_mps2 * change.get("lat", 1.0),
                    steering=steering)
    with pytest.raises(RecordingError, match=match):
        fit_vehicle([wrong], VehicleParams())


def test_vehicle_fit_refuses_a_drive_that_does_not_turn():
    drive = _drive(VehicleParams(), 20.0, 3)
    rng = np.random.default_rng(4)
    n = drive.dynamics_t_s.size
    steering = replace(drive.steering, status_rad=rng.normal(0.0, 0.0005, n))
    straight = replace(drive, yaw_rate_radps=rng.normal(0.0, 0.001, n),
                       lat_accel_mps2=rng.normal(0.0, 0.05, n), steering=steering)
    with pytest.raises(RecordingError, match="do not determine"):
        fit_vehicle([straight], VehicleParams())


def test_stretches_end_at_a_gap_and_beyond_the_lateral_acceleration_bound():
    drive = _drive(VehicleParams(), 20.0, None)
    keep = (drive.dynamics_t_s < 2.5) | (drive.dynamics_t_s >= 2.6)  # 100 ms of frames lost
    ay = drive.lat_accel_mps2.copy()
    ay[(drive.dynamics_t_s >= 5.0) & (drive.dynamics_t_s < 5.05)] = 5.0  # above the bound
    gappy = DrivingFrames("gappy", drive.dynamics_t_s[keep], drive.speed_mps[keep],
                          drive.yaw_rate_radps[keep], ay[keep], drive.steering)
    found = stretches(gappy, 5.0, 3.0)
    assert [(round(s.t_s[0], 2), round(s.t_s[-1], 2)) for s in found] == [
        (0.0, 2.49), (2.6, 4.99), (5.05, 7.99)]
    assert stretches(gappy, 25.0, 3.0) == []  # too slow everywhere
    with pytest.raises(RecordingError, match="no stretch"):
        fit_vehicle([gappy], VehicleParams(), min_speed_mps=25.0)


def test_identify_vehicle_on_the_emulator(emulator_recording, tmp_path):
    """The 60 km/h lane change on mu 0.4 (up to 65 % of the friction used), from a belief far
    off: the plant's tyres (60 / 110 kN/rad, Fiala's brush) and yaw inertia within 5 %, the
    mass held."""
    config = tmp_path / "belief.toml"
    config.write_text("[vehicle]\ncornering_stiffness_front_npr = 80000.0\n"
                      "cornering_stiffness_rear_npr = 90000.0\nyaw_inertia_kgm2 = 2000.0\n")
    out = tmp_path / "car.toml"
    assert controller_main(["identify-vehicle", str(emulator_recording), "--out", str(out),
                            "--config", str(config)]) == 0
    text = out.read_text()
    assert "identify-vehicle" in text.splitlines()[1]
    car = parse_params(text).vehicle
    assert car.cornering_stiffness_front_npr == pytest.approx(60000.0, rel=0.05)
    assert car.cornering_stiffness_rear_npr == pytest.approx(110000.0, rel=0.05)
    assert car.yaw_inertia_kgm2 == pytest.approx(1523.0, rel=0.05)
    assert car.mass_kg == 1412.0


@pytest.mark.parametrize(("flag", "value"), [("--min-speed", "0"), ("--max-lat-accel", "nan")])
def test_identify_vehicle_refuses_a_bad_flag(emulator_recording, tmp_path, capsys, flag, value):
    out = tmp_path / "car.toml"
    assert controller_main(["identify-vehicle", str(emulator_recording), "--out", str(out),
                            flag, value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0] and not out.exists()


def test_identify_vehicle_reads_a_drive_steered_by_hand(emulator_recording, tmp_path):
    """A car's log without SteeringCommand frames (nobody but the driver steered), as .asc."""
    import can

    log = tmp_path / "by_hand.asc"
    with can.LogReader(str(emulator_recording)) as reader, can.ASCWriter(str(log)) as writer:
        for msg in reader:
            if msg.arbitration_id != 0x80:  # SteeringCommand
                writer.on_message_received(msg)
    out = tmp_path / "car.toml"
    assert controller_main(["identify-vehicle", str(log), "--out", str(out)]) == 0
    car = parse_params(out.read_text()).vehicle
    assert car.cornering_stiffness_front_npr == pytest.approx(60000.0, rel=0.05)


@pytest.mark.parametrize("case", ["out-dir", "dbc"])
def test_identify_commands_refuse_a_bad_out_or_dbc(emulator_recording, tmp_path, capsys, case):
    bad_dbc = tmp_path / "bad.dbc"
    bad_dbc.write_text("not a dbc\n")
    for command in ("identify-vehicle", "identify-actuator"):
        args = [command, str(emulator_recording), "--out", str(tmp_path / "car.toml")]
        if case == "out-dir":
            args[3] = str(tmp_path / "missing" / "car.toml")
        else:
            args += ["--dbc", str(bad_dbc)]
        assert controller_main(args) == 2, command
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and ("--out" in err[0] if case == "out-dir" else "bad.dbc" in err[0])
