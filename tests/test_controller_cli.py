"""``python -m controller run``: refuses bad files before the bus, leaves cleanly on signals."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from controller.law.path import ReferencePath
from controller.law.path_file import write_csv

pytestmark = [pytest.mark.bus, pytest.mark.timeout(120)]
ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}


def _path_file(tmp_path: Path) -> Path:
    x = np.linspace(0.0, 300.0, 601)
    f = tmp_path / "path.csv"
    write_csv(ReferencePath.from_points(x, np.zeros_like(x)), f)
    return f


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "controller", "run", *args], env=ENV,
                          capture_output=True, text=True, timeout=100)


def test_a_malformed_path_is_refused_naming_the_line(tmp_path: Path):
    bad = tmp_path / "bad.csv"
    bad.write_text("x_m,y_m\n0,0\n1,0\n2,nan\n3,0\n")
    r = _run("--path", str(bad), "--bus", f"virtual:{uuid.uuid4().hex}")
    assert r.returncode == 2
    assert f"{bad}:4:" in r.stderr and "y_m" in r.stderr


@pytest.mark.parametrize(("config", "field"), [
    ("[vehicle]\nmass_kg = -5\n", "mass_kg"),
    ("[limits]\nmax_rate_radps = 1.0\n", "safety requirement"),
    ("[node]\nsample_time_s = 0.01\n", "control period"),
    ("[mpc]\nhorizon = 0\n", "horizon"),
])
def test_a_bad_configuration_is_refused_naming_the_field(tmp_path: Path, config: str,
                                                         field: str):
    cfg = tmp_path / "car.toml"
    cfg.write_text(config)
    r = _run("--path", str(_path_file(tmp_path)), "--config", str(cfg), "--speeds", "20",
             "--bus", f"virtual:{uuid.uuid4().hex}")
    assert r.returncode == 2, r.stderr
    assert field in r.stderr


@pytest.mark.parametrize(("args", "name"), [
    (["--duration", "nan"], "--duration"),  # ran forever
    (["--duration", "-1"], "--duration"),  # was taken: no cycle, exit 0
    (["--duration", "inf"], "--duration"),
    (["--duration", "1e9"], "--duration"),
    (["--internals", "/nonexistent/x.jsonl"], "--internals"),  # opened after the bus: traceback
    (["--speeds", "abc"], "--speeds"),
    (["--speeds", "1:1e7"], "--speeds"),  # 20 million speeds, every grid point built
    (["--bitrate", "0"], "--bitrate"),
    (["--bus", "bogus:x"], "--bus"),
    (["--sched-fifo", "0"], "--sched-fifo"),
    (["--sched-fifo", "100"], "--sched-fifo"),
    (["--cpu-affinity", "999"], "--cpu-affinity"),
    (["--cpu-affinity", "1-0"], "--cpu-affinity"),
    (["--cpu-affinity", "x"], "--cpu-affinity"),
])
def test_a_bad_value_exits_2_with_one_line_naming_the_argument(tmp_path: Path, args: list[str],
                                                               name: str):
    # the last of a repeated option wins: a good run of 0.2 s but for the one bad value
    r = _run("--path", str(_path_file(tmp_path)), "--speeds", "20", "--duration", "0.2",
             "--bus", f"virtual:{uuid.uuid4().hex}", *args)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("error: ") and r.stderr.count("\n") == 1, r.stderr
    assert name in r.stderr and "Traceback" not in r.stderr


def test_the_mpc_horizon_of_either_profile_is_bounded(tmp_path: Path):
    """``[mpc] horizon = 100000`` (the paper profile's MPC) asked for 5.7 GB; the tubesteer
    profile does not run that MPC but takes the same file."""
    for text in ('[mpc]\nprofile = "paper"\nhorizon = 101\n', "[mpc]\nhorizon = 101\n"):
        cfg = tmp_path / "car.toml"
        cfg.write_text(text)
        r = _run("--path", str(_path_file(tmp_path)), "--config", str(cfg), "--speeds", "20",
                 "--duration", "0.2", "--bus", f"virtual:{uuid.uuid4().hex}")
        assert r.returncode == 2 and "mpc.horizon" in r.stderr, r.stderr
        assert r.stderr.count("\n") == 1, r.stderr


def test_tube_refuses_a_speed_beyond_the_bound(capsys):
    from controller.__main__ import main

    assert main(["tube", "--speed", "1e9"]) == 2
    assert "--speed" in capsys.readouterr().err


def test_a_negative_cpu_latency_is_refused_before_the_bus(tmp_path: Path):
    r = _run("--path", str(_path_file(tmp_path)), "--cpu-latency-us", "-1",
             "--bus", f"virtual:{uuid.uuid4().hex}")
    assert r.returncode == 2 and "--cpu-latency-us" in r.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_node_cleanly(tmp_path: Path, sig: signal.Signals):
    proc = subprocess.Popen(
        [sys.executable, "-m", "controller", "run", "--path", str(_path_file(tmp_path)),
         "--speeds", "20", "--bus", f"virtual:{uuid.uuid4().hex}"],
        env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            line = proc.stderr.readline()
            if "prepared" in line or not line:
                break
        time.sleep(0.5)  # a few cycles with no inputs: OFF, commands not enabled
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["cycles"] >= 10
    assert summary["mode"] == "OFF"
    assert summary["counts"].get("internal_errors", 0) == 0


def test_profiles_and_tubes_of_the_command_line(tmp_path: Path):
    path = str(_path_file(tmp_path))
    bus = f"virtual:{uuid.uuid4().hex}"
    r = _run("--path", path, "--profile", "tubesteer", "--tube", "paper", "--bus", bus)
    assert r.returncode == 2 and "--tube paper" in r.stderr and "tubesteer" in r.stderr
    r = _run("--path", path, "--profile", "paper", "--tube", "probabilistic", "--bus", bus)
    assert r.returncode == 2 and "--tube probabilistic" in r.stderr


def _tube(*args: str) -> dict:
    r = subprocess.run([sys.executable, "-m", "controller", "tube", "--speed", "22.2", "--json",
                        *args], env=ENV, capture_output=True, text=True, timeout=100)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_tube_prints_the_profile_s_design(tmp_path: Path):
    out = _tube()  # the default profile: tubesteer, its probabilistic tube
    assert out["profile"] == "tubesteer" and out["tube"] == "probabilistic"
    assert len(out["margin_ay_mps2"]) == out["horizon"] == len(out["margin_angle_rad"])
    assert 0.0 < out["margin_ay_mps2"][0] < out["lateral_acceleration_max_mps2"]
    assert out["tube_exists"] and len(out["K"]) == 5
    rigorous = _tube("--tube", "rigorous")
    assert rigorous["margin_ay_mps2"][-1] > rigorous["margin_ay_mps2"][0] > 0.0
    assert rigorous["margin_angle_rad"][-1] > 0.0
    cfg = tmp_path / "car.toml"
    cfg.write_text('[mpc]\nprofile = "paper"\nhorizon = 6\n[lookahead]\nhorizon = 12\n')
    assert _tube("--config", str(cfg))["horizon"] == 6  # the file's profile: paper
    over = _tube("--config", str(cfg), "--profile", "tubesteer")
    assert over["profile"] == "tubesteer" and over["horizon"] == 12
    assert _tube("--profile", "paper")["tube"] == "paper"


@pytest.mark.parametrize("command", ["", "run", "tube", "identify-actuator", "identify-w"])
def test_every_subcommand_says_what_it_does(capsys, command: str):
    from controller.__main__ import main

    with pytest.raises(SystemExit):
        main([command, "--help"] if command else ["--help"])
    out = capsys.readouterr().out
    description = out.split("\n\n")[1]
    assert not description.startswith(("options", "usage", "positional")), out
    assert len(description) > 40
    for developer_text in ("SUBCOMMANDS", ":data:", ":mod:", "registered"):
        assert developer_text not in out, developer_text


def test_plant_emulator_run_says_what_it_does(capsys):
    from plant_emulator.__main__ import main

    with pytest.raises(SystemExit):
        main(["run", "--help"])
    description = capsys.readouterr().out.split("\n\n")[1]
    assert description.startswith("Run the plant emulator")


def test_shadow_mode_is_said_at_start_and_never_enables_a_command(tmp_path: Path):
    """``--shadow`` on a bus with no car: the node says so at start, runs, and the internals
    file holds no enabled cycle (the mode machine of a shadow node: tests/test_node.py)."""
    internals = tmp_path / "internals.jsonl"
    r = _run("--path", str(_path_file(tmp_path)), "--speeds", "20", "--shadow",
             "--duration", "0.5", "--internals", str(internals),
             "--bus", f"virtual:{uuid.uuid4().hex}")
    assert r.returncode == 0, r.stderr
    assert "shadow mode: never steers" in r.stderr
    rows = [json.loads(line) for line in internals.read_text().splitlines()]
    assert len(rows) >= 10 and not any(row["enabled"] for row in rows)


@pytest.mark.skipif(os.geteuid() != 0, reason="FIFO scheduling and mlockall need root")
def test_the_real_time_options_are_applied_and_said_at_start(tmp_path: Path):
    r = _run("--path", str(_path_file(tmp_path)), "--speeds", "20", "--duration", "0.3",
             "--sched-fifo", "10", "--cpu-affinity", "0", "--lock-memory",
             "--bus", f"virtual:{uuid.uuid4().hex}")
    assert r.returncode == 0, r.stderr
    assert "real time: CPUs 0, SCHED_FIFO priority 10, memory locked" in r.stderr
