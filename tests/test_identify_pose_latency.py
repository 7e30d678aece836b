"""``python -m controller identify-pose-latency``: the localisation's latency from PoseHeading
against VehicleDynamics frames (controller.identify.pose_latency)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.__main__ import main as controller_main
from controller.identify.pose_latency import Headings, fit_pose_latency
from controller.identify.recording import RecordingError
from controller.node.params import parse_params


def _headings(latency_s: float, yaw_rate, seconds: float = 20.0, seed: int = 1) -> Headings:
    """A car whose yaw rate is ``yaw_rate(t)``: a gyro at 100 Hz 0.3 % over scale and 0.002
    rad/s off, poses at 50 Hz with 0.002 rad of noise, each taken ``latency_s`` before it is
    stamped."""
    rng = np.random.default_rng(seed)
    fine = np.arange(0.0, seconds, 0.0005)
    heading = np.concatenate(([0.0], np.cumsum(yaw_rate(fine[:-1]) * 0.0005)))
    gyro_t = np.arange(0.3, seconds - 0.3, 0.01)
    r = 1.003 * yaw_rate(gyro_t) + 0.002 + 0.001 * rng.standard_normal(gyro_t.size)
    integral = np.concatenate(([0.0], np.cumsum(0.5 * (r[1:] + r[:-1]) * np.diff(gyro_t))))
    pose_t = np.arange(0.6, seconds - 0.3, 0.02)
    psi = np.interp(pose_t - latency_s, fine, heading) + 0.002 * rng.standard_normal(pose_t.size)
    return Headings("synthetic", gyro_t, integral, pose_t, psi)


def _weaving(t):
    return 0.15 * np.sin(2.0 * math.pi * 0.3 * t) + 0.05 * np.sin(2.0 * math.pi * 0.8 * t)


@pytest.mark.parametrize("latency_s", [0.0, 0.037, 0.12])
def test_the_latency_of_a_weaving_car_is_recovered(latency_s):
    fit = fit_pose_latency([_headings(latency_s, _weaving)])
    assert fit.latency_s == pytest.approx(latency_s, abs=0.004)
    assert fit.sigma_s <= 0.004
    assert abs(fit.latency_s - latency_s) <= 3.0 * fit.sigma_s + 0.001


def test_a_yaw_rate_that_does_not_change_cannot_tell_the_latency():
    with pytest.raises(RecordingError, match="changes too little"):
        fit_pose_latency([_headings(0.05, lambda t: np.full_like(t, 0.1))])


def test_recordings_too_short_for_a_window_are_refused():
    short = _headings(0.05, _weaving, seconds=1.2)
    with pytest.raises(RecordingError, match="at least 10 windows"):
        fit_pose_latency([short], window_s=0.5)


@pytest.fixture(scope="module")
def late_pose_recording(tmp_path_factory):
    """6 s of the paper's lane change at 60 km/h with the pose 60 ms late; the controller
    believes it is not late."""
    from hil.harness import RunSpec, run_lockstep
    from hil.scenario import load_scenario, with_values

    out = tmp_path_factory.mktemp("late_pose")
    scenario = with_values(load_scenario("paper_60kph_mu04_nominal"),
                           {"sensors.pose_latency_s": 0.06, "duration_s": 6.0})
    run_lockstep(scenario, RunSpec(), out)
    return out / "traffic.mcap"


def test_identify_pose_latency_on_the_emulator(late_pose_recording, tmp_path, capsys):
    out = tmp_path / "p.toml"
    assert controller_main(["identify-pose-latency", str(late_pose_recording), "--out",
                            str(out)]) == 0
    text = out.read_text()
    assert "identify-pose-latency" in text.splitlines()[1]
    assert parse_params(text).estimator.pose_latency_s == pytest.approx(0.06, abs=0.01)
    assert "pose latency" in capsys.readouterr().out


@pytest.mark.parametrize(("flag", "value"), [("--max-latency", "0"), ("--max-latency", "0.6"),
                                             ("--step", "nan"), ("--window", "10")])
def test_identify_pose_latency_refuses_a_bad_flag(late_pose_recording, tmp_path, capsys, flag,
                                                  value):
    out = tmp_path / "p.toml"
    assert controller_main(["identify-pose-latency", str(late_pose_recording), "--out",
                            str(out), flag, value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0] and not out.exists()


def test_a_log_without_poses_is_refused_by_name(tmp_path, capsys):
    import can

    from dbc.codec import Sender, load_database

    log = tmp_path / "dynamics.asc"
    sender = Sender(load_database())
    with can.Logger(str(log)) as logger:
        for k in range(50):
            logger(sender.pack("VehicleDynamics", {"VehicleSpeed": 10.0, "YawRate": 0.0,
                                                   "LatAccel": 0.0}, timestamp=0.01 * k))
    out = tmp_path / "p.toml"
    assert controller_main(["identify-pose-latency", str(log), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "PoseHeading" in err[0] and not out.exists()


def _log(path, h: Headings, copies: int = 1, echo_s: float = 0.0) -> None:
    """``h`` as bus frames in a python-can log (the gyro from the integral's differences),
    each frame written ``copies`` times, ``echo_s`` apart (two channels, a transmit echo)."""
    import can

    from dbc.codec import Sender, load_database

    sender = Sender(load_database())
    rates = np.diff(h.yaw_integral_rad) / np.diff(h.gyro_t_s)
    frames = [(t, "VehicleDynamics", {"VehicleSpeed": 20.0, "YawRate": r, "LatAccel": 0.0})
              for t, r in zip(h.gyro_t_s[1:], rates, strict=True)]
    frames += [(t, "PoseHeading", {"PoseStatus": 1, "PoseHeading": psi % math.tau,
                                   "PoseStdDevXY": 0.02, "PoseStdDevHeading": 0.002})
               for t, psi in zip(h.pose_t_s, h.heading_rad, strict=True)]
    with can.Logger(str(path)) as logger:
        for t, name, values in sorted(frames, key=lambda f: f[0]):
            for k in range(copies):
                logger(sender.pack(name, values, timestamp=float(t) + k * echo_s))


def test_a_log_with_every_frame_twice_reads_as_one_with_every_frame_once(tmp_path):
    h = _headings(0.05, _weaving, seconds=8.0)
    results = []
    for copies, echo_s in ((1, 0.0), (2, 0.0), (2, 50e-6), (2, 0.001)):
        log = tmp_path / f"drive{copies}_{echo_s}.asc"
        _log(log, h, copies, echo_s)
        out = tmp_path / f"p{copies}_{echo_s}.toml"
        assert controller_main(["identify-pose-latency", str(log), "--out", str(out)]) == 0
        results.append(parse_params(out.read_text()).estimator.pose_latency_s)
    assert results[0] == pytest.approx(0.05, abs=0.006)
    assert results[1] == results[0]
    assert results[2:] == pytest.approx([results[0]] * 2, abs=0.0015)
