"""``python -m hil``: controller configs and speeds into runs, bad values refused, the paper's
matrix over both profiles, figures over the judged window, the real-time controller's file."""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from controller.law.path import ReferencePath
from controller.node.params import load_params, profile_defaults
from controller.node.run import load_config
from hil import geometry
from hil.__main__ import main
from hil.harness import RunSpec, controller_setup, run_lockstep, truth_arrays
from hil.paper import paper_report
from hil.plots import judged_truth
from hil.realtime import write_inputs
from hil.report import A_Y_LIMIT_MPS2, run_metrics
from hil.scenario import PAPER_MATRIX, ScenarioError, load_scenario, with_speed

pytestmark = [pytest.mark.bus, pytest.mark.timeout(120)]

ROW_KEYS = ("scenario", "profile", "controller", "label", "max_abs_e_y_m", "rms_e_y_m",
            "max_abs_a_y_mps2", "time_above_0p4g_s", "path_time_above_0p4g_s",
            "hard_feasible_fraction", "steering_limits_respected", "rate_limited_fraction")


def _config(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "car.toml"
    f.write_text(text)
    return f


@pytest.mark.parametrize(("args", "names"), [
    (["--config", "/nonexistent/car.toml"], "--config"),
    (["--config", "MALFORMED"], "--config"),
    (["--speed-kmh", "0"], "--speed-kmh"),
    (["--speed-kmh", "-10"], "--speed-kmh"),
    (["--speed-kmh", "nan"], "--speed-kmh"),
    (["--speed-kmh", "1"], "--speed-kmh"),  # below the plant model's validity
    (["--profile", "tubesteer", "--tube", "paper"], "--tube"),
    (["--duration", "-1"], "--duration"),
    (["--duration", "nan"], "--duration"),
    (["--duration", "inf"], "--duration"),
    (["--duration", "1e9"], "--duration"),
    (["--out", "/proc/x"], "--out"),
    (["--out", "/proc"], "--out"),
    (["--realtime", "--bus", "bogus:x"], "--bus"),
    (["--realtime", "--bus", "bogus:x", "--duration", "nan"], "--duration"),
    (["--controller", "conventional", "--tube", "rigorous"], "--tube"),
    (["--disturbance", "continuous"], "--disturbance"),
    (["--profile", "tubesteer", "--disturbance", "per_sample"], "--disturbance"),
])
def test_bad_values_exit_2_with_one_line_naming_the_argument(tmp_path: Path, capsys,
                                                             args: list[str], names: str):
    if "MALFORMED" in args:
        args = ["--config", str(_config(tmp_path, "[mpc]\nhorizon = \n"))]
    code = main(["run", "--scenario", "paper_60kph_mu04_nominal", "--out",
                 str(tmp_path / "o"), *args])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("error: ") and err.count("\n") == 1 and names in err, err
    assert "Traceback" not in err


def test_a_real_time_bus_that_cannot_be_opened_exits_2_before_any_file(tmp_path: Path,
                                                                        capsys):
    out = tmp_path / "o"
    code = main(["run", "--scenario", "paper_60kph_mu04_nominal", "--out", str(out),
                 "--realtime", "--bus", "socketcan:nosuch0", "--duration", "1"])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: --bus 'socketcan:nosuch0'"), err
    assert err.count("\n") == 1
    assert list(out.iterdir()) == []  # no recording of a run that never started


def test_paper_refuses_an_output_directory_it_cannot_write(capsys):
    assert main(["paper", "--out", "/proc/x"]) == 2
    assert "--out /proc/x" in capsys.readouterr().err


def test_paper_refuses_a_tube_one_of_its_profiles_lacks(tmp_path: Path, capsys):
    assert main(["paper", "--tube", "paper", "--out", str(tmp_path)]) == 2
    assert "--tube paper" in capsys.readouterr().err
    assert not (tmp_path / "summary.json").exists()


def test_speed_override_sets_the_initial_and_the_driver_speed(tmp_path: Path):
    s = with_speed(load_scenario("paper_60kph_mu04_nominal"), 50.0 / 3.6)
    assert s.speed_mps == pytest.approx(50.0 / 3.6)
    assert s.plant.speed_hold.setpoint_mps == pytest.approx(50.0 / 3.6)
    # the text the real-time plant starts from says so too
    files = write_inputs(s, RunSpec("robust"), tmp_path)
    plant = tomllib.loads(files["plant"].read_text())
    assert plant["initial"]["speed_mps"] == pytest.approx(50.0 / 3.6)
    assert plant["driver"]["speed_mps"] == pytest.approx(50.0 / 3.6)
    with pytest.raises(ScenarioError, match="--speed-kmh"):
        with_speed(s, math.nan)


def test_a_config_reaches_the_lockstep_controller_with_the_speed_override(tmp_path: Path):
    cfg = _config(tmp_path, '[mpc]\nprofile = "paper"\nhorizon = 6\n')
    out = tmp_path / "run"
    assert main(["run", "--scenario", "paper_80kph_mu06_nominal", "--controller",
                 "conventional", "--config", str(cfg), "--speed-kmh", "70", "--duration", "1.5",
                 "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["profile"] == "paper" and report["controller"] == "conventional"
    assert report["speed_mps"] == pytest.approx(70 / 3.6)
    for key in ROW_KEYS:
        assert key in report, key
    # the horizon of the file in the controller's plans
    scenario = replace(load_scenario("paper_80kph_mu06_nominal"), duration_s=1.0)
    data = run_lockstep(scenario, RunSpec("conventional", profile="paper"),
                        setup=load_config(cfg, "paper"))
    assert {len(c.mpc.nominal_inputs) for c in data.cycles if c.mpc is not None} == {6}


def test_a_config_is_laid_over_the_profile_asked_for(tmp_path: Path):
    cfg = _config(tmp_path, '[mpc]\nprofile = "paper"\nhorizon = 6\n[lookahead]\nhorizon = 12\n')
    assert load_config(cfg).profile == "paper"
    p = load_config(cfg, "tubesteer")
    assert p.profile == "tubesteer" and p.mpc.horizon == 6 and p.lookahead.horizon == 12
    assert p.estimator == profile_defaults("tubesteer").estimator
    assert load_config(None, "paper") == profile_defaults("paper")
    assert load_config(None) == profile_defaults("tubesteer")


@pytest.mark.parametrize(("profile", "text", "check"), [
    ("tubesteer", "[lookahead]\nhorizon = 12\n[actuator]\ndead_time_s = 0.04\n",
     lambda p: p.lookahead.horizon == 12 and p.actuator.dead_time_s == 0.04),
    ("paper", '[mpc]\nprofile = "paper"\nhorizon = 6\n[vehicle]\nmass_kg = 1300.0\n',
     lambda p: p.mpc.horizon == 6 and p.vehicle.mass_kg == 1300.0),
])
def test_the_real_time_controller_file_holds_the_whole_setup(tmp_path: Path, profile: str,
                                                              text: str, check):
    scenario = load_scenario("paper_60kph_mu04_nominal")
    spec = RunSpec("robust", profile=profile)
    setup = load_config(_config(tmp_path, text), profile)
    files = write_inputs(scenario, spec, tmp_path / "rt", setup)
    written = load_params(files["config"])
    assert written == controller_setup(scenario, spec, setup)
    assert written.profile == profile and check(written)


def test_path_time_above_the_limit_is_the_reference_demand():
    # a 100 m circle at 22 m/s demands 4.84 m/s^2 > 0.4 g all along
    circle = geometry.circle(radius_m=100.0, length_m=200.0)
    t = geometry.time_above_lateral_acceleration_s(circle, 22.0, A_Y_LIMIT_MPS2)
    assert t == pytest.approx(circle.length_m / 22.0, rel=0.01)
    assert geometry.time_above_lateral_acceleration_s(circle, 15.0, A_Y_LIMIT_MPS2) == 0.0
    x = np.linspace(0.0, 100.0, 201)
    straight = ReferencePath.from_points(x, np.zeros_like(x))
    assert geometry.time_above_lateral_acceleration_s(straight, 30.0, A_Y_LIMIT_MPS2) == 0.0


def test_figures_end_where_the_judged_window_ends():
    # past the path's end the car runs straight on: a spike in e_y that is not tracking
    data = run_lockstep(load_scenario("paper_80kph_mu06_light"),
                        RunSpec("conventional", profile="paper"))
    raw, shown = truth_arrays(data), judged_truth(data)
    assert np.nanmax(np.abs(raw["e_y_m"])) > 1.0
    assert np.nanmax(np.abs(shown["e_y_m"])) < 0.5
    assert np.isnan(shown["e_y_m"][-1]) and np.isfinite(shown["e_y_m"]).sum() > 400
    m = run_metrics(data)
    assert np.nanmax(np.abs(shown["e_y_m"])) == pytest.approx(m["max_abs_e_y_m"])


def test_the_paper_report_judges_each_profile(tmp_path: Path):
    scenario = replace(load_scenario("paper_60kph_mu04_nominal"), duration_s=1.0)
    one = run_metrics(run_lockstep(scenario, RunSpec("robust"), tmp_path))
    for key in ROW_KEYS:
        assert key in one, key
    assert 0.0 <= one["hard_feasible_fraction"] <= 1.0
    assert 0.0 <= one["rate_limited_fraction"] <= 1.0
    rows = []
    for name in PAPER_MATRIX:
        for profile, labels in (("tubesteer", ("tubesteer-robust-probabilistic",
                                               "tubesteer-conventional")),
                                ("paper", ("robust-paper", "conventional"))):
            for controller, label in zip(("robust", "conventional"), labels, strict=True):
                e_y = 0.1 if (profile == "tubesteer") == (controller == "robust") else 0.2
                rows.append({**one, "scenario": name, "profile": profile,
                             "controller": controller, "label": label, "max_abs_e_y_m": e_y})
    text = paper_report(rows, [], tmp_path, 1.0, ("tubesteer", "paper"))
    assert "| metric | tubesteer-robust-probabilistic | tubesteer-conventional | robust-paper " \
           "| conventional |" in text
    tube, paper = text.split("## The paper's claims, tubesteer profile")[1].split(
        "## The paper's claims, paper profile")
    held = "paper_60kph_mu04_nominal: robust MPC has the smaller lateral error: HELD"
    assert held in tube and held not in paper


def test_the_rate_limit_share_is_judged_on_the_run_s_own_limits(tmp_path: Path):
    from controller.law.limiter import SteeringLimits
    from dbc.codec import load_database
    from hil.mcap_reader import iter_frames
    from hil.report import command_limits

    tight = SteeringLimits(max_rate_radps=math.radians(2.0))
    scenario = replace(load_scenario("paper_80kph_mu06_nominal"), duration_s=4.0)
    setup = replace(profile_defaults("tubesteer"), limits=tight)
    data = run_lockstep(scenario, RunSpec("robust"), tmp_path, setup=setup)
    assert data.setup is not None and data.setup.limits == tight
    frames = list(iter_frames(data.recording))
    db = load_database()
    own = command_limits(frames, db, tight)["rate_limited_fraction"]
    default = command_limits(frames, db)["rate_limited_fraction"]
    assert own > default == 0.0
    assert run_metrics(data)["rate_limited_fraction"] == own


def test_the_paper_report_shows_the_wall_time_under_its_name(tmp_path: Path):
    scenario = replace(load_scenario("paper_60kph_mu04_nominal"), duration_s=0.5)
    one = run_metrics(run_lockstep(scenario, RunSpec("robust"), tmp_path))
    one["wall_time_s"] = {"p50": 0.00125, "p99": 0.0025, "max": 0.003}
    one["solve_time_s"] = {"p50": 0.5, "p99": 0.5, "max": 0.5}
    rows = [{**one, "scenario": name, "profile": "tubesteer", "controller": c}
            for name in PAPER_MATRIX for c in ("robust", "conventional")]
    text = paper_report(rows, [], tmp_path, 1.0, ("tubesteer",))
    assert "| MPC update + solve wall time p50 [ms] | 1.250 | 1.250 |" in text
    assert "| MPC update + solve wall time p99 [ms] | 2.500 | 2.500 |" in text
    assert "solve time p50" not in text.replace("update + solve wall time p50", "")


def test_a_recording_holds_the_reference_path(tmp_path: Path):
    from controller.law.path_file import parse_csv
    from hil.mcap_reader import inspect_recording

    scenario = replace(load_scenario("paper_60kph_mu04_nominal"), duration_s=0.2)
    data = run_lockstep(scenario, RunSpec("robust"), tmp_path)
    meta = inspect_recording(data.recording).metadata
    path = parse_csv(meta["path"]["csv"])
    np.testing.assert_array_equal(path.x_m, scenario.path.x_m)
    np.testing.assert_array_equal(path.y_m, scenario.path.y_m)
    assert meta["scenario"]["toml"] == scenario.text


@pytest.mark.parametrize("command", ["run", "paper", "list", "recover"])
def test_every_subcommand_says_what_it_does(capsys, command: str):
    with pytest.raises(SystemExit):
        main([command, "--help"])
    out = capsys.readouterr().out
    description = out.split("\n\n")[1]
    assert not description.startswith(("options", "usage")) and len(description) > 40, out
    assert ":data:" not in out and ":mod:" not in out
    if command == "paper":
        assert "real-time" not in out
    if command == "run":
        assert "tubesteer: probabilistic, rigorous; paper: paper, rigorous" in " ".join(
            out.split())


def test_without_matplotlib_a_run_is_judged_and_the_missing_extra_named(tmp_path: Path):
    """The in-car install has no plotting (matplotlib is the ``hil`` extra): ``hil run`` still
    runs, writes its recording and report, and says which extra draws the figure."""
    import subprocess
    import sys

    code = ("import sys; sys.modules['matplotlib'] = None\n"  # as if not installed
            "from hil.__main__ import main\n"
            "sys.exit(main(sys.argv[1:]))")
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-c", code, "run", "--scenario", "check_step_1m_60kph",
                        "--duration", "1.0", "--out", str(out)], capture_output=True,
                       text=True, timeout=100, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    assert "pip install 'tubesteer[hil]'" in r.stderr
    assert (out / "report.json").exists() and (out / "traffic.mcap").exists()
    assert not (out / "run.png").exists()
