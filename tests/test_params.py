"""Parameter files and the ``python -m controller tube`` command line."""

import json
import math
from pathlib import Path

import pytest

from controller.__main__ import main
from controller.law.disturbance import (
    TABLE1_HALFWIDTH,
    ContinuousDisturbance,
    DisturbanceBox,
    ParameterRangeDisturbance,
)
from controller.law.model import VehicleParams
from controller.law.mpc_config import MpcConfig, TubeKind
from controller.node.params import (
    ControllerParams,
    ParamsError,
    dump_params,
    load_params,
    parse_params,
    profile_defaults,
)

FULL = """
[vehicle]
mass_kg = 1500
yaw_inertia_kgm2 = 1600.0
cornering_stiffness_front_npr = 55000.0

[disturbance]
per_sample = [0.01, 0.005, 0.01, 0.005]

[mpc]
horizon = 6
tube = "none"
solver = "osqp"

[mpc.bounds]
lateral_error_max_m = 0.8

[mpc.weights]
state_weights = [5.0, 0.0, 1.0, 0.0]

[mpc.osqp]
eps_abs = 1e-4
polishing = false

[mpc.grid]
min_mps = 5.0
max_mps = 30.0
step_mps = 1.0
"""


def test_empty_file_gives_the_tubesteer_profile_defaults() -> None:
    p = parse_params("")
    assert p == profile_defaults("tubesteer")
    assert p.profile == "tubesteer"
    assert p.vehicle == VehicleParams()
    assert p.disturbance == DisturbanceBox()
    assert p.estimator.disturbance_state


def test_paper_profile_gives_the_dataclass_defaults() -> None:
    p = parse_params('[mpc]\nprofile = "paper"\n')
    assert p == ControllerParams()
    assert p.mpc == MpcConfig()


def test_a_table_keeps_the_profile_defaults_it_does_not_set() -> None:
    p = parse_params("[estimator]\ngate_probability = 0.99\n[lookahead]\nhorizon = 12\n")
    assert p.estimator.disturbance_state  # the tubesteer default, not the dataclass's
    assert p.estimator.gate_probability == 0.99
    assert p.lookahead.horizon == 12
    assert p.lookahead.weights == profile_defaults().lookahead.weights


def test_an_unknown_profile_is_refused_naming_the_key() -> None:
    with pytest.raises(ParamsError, match=r"mpc\.profile"):
        parse_params('[mpc]\nprofile = "fast"\n')


def test_full_file_sets_every_section(tmp_path) -> None:
    f = tmp_path / "car.toml"
    f.write_text(FULL)
    p = load_params(f)
    assert p.vehicle.mass_kg == 1500.0 and isinstance(p.vehicle.mass_kg, float)
    assert p.vehicle.cg_to_front_m == VehicleParams().cg_to_front_m
    assert p.disturbance == DisturbanceBox((0.01, 0.005, 0.01, 0.005))
    assert p.mpc.horizon == 6 and p.mpc.tube is TubeKind.NONE
    assert p.mpc.bounds.lateral_error_max_m == 0.8
    assert p.mpc.weights.state_weights == (5.0, 0.0, 1.0, 0.0)
    assert p.mpc.osqp.eps_abs == 1e-4 and p.mpc.osqp.polishing is False
    assert list(p.mpc.grid.speeds()) == [float(v) for v in range(5, 31)]


def test_the_other_ways_to_give_w() -> None:
    p = parse_params("[disturbance]\ncontinuous = [0.03, 0.01, 0.02, 0.01]")
    assert p.disturbance == ContinuousDisturbance(TABLE1_HALFWIDTH)
    p = parse_params("[disturbance.parameter_ranges]\nmass_kg = [1100, 1500]\n"
                     "friction = [0.8, 1.0]\nstate_halfwidth = [0.5, 0.5, 0.1, 0.2]\n"
                     "input_halfwidth_rad = 0.1")
    assert isinstance(p.disturbance, ParameterRangeDisturbance)
    assert p.disturbance.ranges.mass_kg == (1100.0, 1500.0)
    box = p.disturbance.at_speed(p.vehicle, 22.2, 0.02)
    assert all(v > 0 for v in box.halfwidth)


@pytest.mark.parametrize("text, field", [
    ("[vehicle]\nmass_kg = -1412.0", "mass_kg"),
    ("[vehicle]\ncg_to_rear_m = 0.0", "cg_to_rear_m"),
    ("[vehicle]\nmass_kg = \"heavy\"", "vehicle.mass_kg"),
    ("[vehicle]\nmass_kg = nan", "vehicle.mass_kg"),
    ("[vehicle]\nmas_kg = 1412.0", "vehicle.mas_kg"),
    ("[mpc.grid]\nmin_mps = 0.0", "min_mps"),
    ("[mpc.grid]\nmin_mps = -3.0\nmax_mps = 10.0", "min_mps"),
    ("[mpc.grid]\nmin_mps = 20.0\nmax_mps = 10.0", "max_mps"),
    ("[mpc]\nhorizon = 0", "horizon"),
    ("[mpc]\nhorizon = 4.5", "mpc.horizon"),
    ("[mpc]\nhorizon = 100000", "mpc.horizon"),
    ("[mpc]\nprofile = \"paper\"\nhorizon = 101", "mpc.horizon"),
    ("[mpc]\ntube = \"robust\"", "mpc.tube"),
    ("[mpc]\nsample_time_s = -0.02", "sample_time_s"),
    ("[mpc.bounds]\nsteering_angle_max_rad = -0.4", "steering_angle_max_rad"),
    ("[mpc.weights]\nstate_weights = [1.0, 0.0, 1.0]", "mpc.weights.state_weights"),
    ("[mpc.weights]\ninput_weight = 0.0", "input_weight"),
    ("[mpc.osqp]\nmax_iter = 0", "max_iter"),
    ("[disturbance]\nper_sample = [0.03, -0.01, 0.02, 0.01]", "halfwidth[1]"),
    ("[disturbance]\nper_sample = [0.03]\ncontinuous = [0.1, 0.1, 0.1, 0.1]", "disturbance"),
    ("[disturbance]\nbox = [0.03, 0.01, 0.02, 0.01]", "disturbance.box"),
    ("[disturbance.parameter_ranges]\nmass_kg = [1500, 1100]\n"
     "state_halfwidth = [1, 1, 1, 1]\ninput_halfwidth_rad = 0.1", "mass_kg"),
    ("[disturbance.parameter_ranges]\nmass_kg = [1100, 1500]", "state_halfwidth"),
    ("[controller]\nhorizon = 4", "controller"),
    # one model of the car's yaw in the filter and the MPC
    ("[lookahead]\nroad_yaw_acceleration = false", r"\(false\) and estimator.* \(true\)"),
    ("[estimator]\nroad_yaw_acceleration = false", r"\(true\) and estimator.* \(false\)"),
    ("[mpc]\nprofile = \"paper\"\n[lookahead]\nroad_yaw_acceleration = true\n"
     "[estimator]\nroad_yaw_acceleration = true", "paper profile"),
    ("[lookahead]\nroad_yaw_acceleration = 1", "road_yaw_acceleration"),
    ("vehicle = 3", "vehicle"),
    # bounds on what is built before the loop: a grid, the mRPI terms, the preview points
    ("[lookahead.grid]\nstep_mps = 0.001", "lookahead.grid"),
    ("[mpc.grid]\nstep_mps = 0.01", "mpc.grid"),
    ("[mpc]\nprofile = \"paper\"\nrpi_max_terms = 100000", "rpi_max_terms"),
    ("[preview]\nmultipliers = [" + ", ".join(["1.0"] * 21) + "]\nweights = ["
     + ", ".join(["0.1"] * 21) + "]", "preview"),
])
def test_malformed_or_impossible_values_are_refused_naming_the_field(text: str, field: str
                                                                     ) -> None:
    with pytest.raises(ParamsError, match=field.replace("[", r"\[").replace("]", r"\]")):
        parse_params(text, "car.toml")


def test_the_road_yaw_acceleration_is_taken_in_the_filter_and_the_mpc_together() -> None:
    """On by default in the tubesteer profile, in both; off in both by the shipped opt-out;
    the paper profile's filter has the paper's constant-curvature model, whatever the
    (unused) [lookahead] says."""
    default = parse_params("")
    assert default.lookahead.road_yaw_acceleration and default.estimator.road_yaw_acceleration
    off = load_params(Path(__file__).parents[1] / "configs" / "constant_curvature.toml")
    assert not off.lookahead.road_yaw_acceleration
    assert not off.estimator.road_yaw_acceleration
    paper = parse_params("[mpc]\nprofile = \"paper\"\n")
    assert not paper.estimator.road_yaw_acceleration


def test_malformed_toml_names_the_file_and_line(tmp_path) -> None:
    f = tmp_path / "bad.toml"
    f.write_text("[vehicle]\nmass_kg = 1412.0\nyaw_inertia_kgm2 = \n")
    with pytest.raises(ParamsError, match=r"bad\.toml: malformed TOML.*line 3"):
        load_params(f)
    with pytest.raises(ParamsError, match="cannot read"):
        load_params(tmp_path / "missing.toml")


def test_tube_command_prints_the_design_consistent_with_table1(capsys) -> None:
    assert main(["tube", "--profile", "paper", "--speed", "22.2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("speed_mps", "Ad", "Bd", "K", "eig_abs_AK", "w_box", "horizon", "z_halfwidth",
                "u_tightening_rad", "x_bar", "u_bar", "terminal_halfspaces"):
        assert key in out, key
    assert out["speed_mps"] == 22.2 and out["horizon"] == 4 and out["tube"] == "paper"
    assert out["w_box"] == list(TABLE1_HALFWIDTH)
    assert out["vehicle"]["mass_kg"] == 1412.0 and out["vehicle"]["cg_to_front_m"] == 1.016
    assert len(out["Ad"]) == 4 and len(out["Bd"]) == 4 and len(out["K"]) == 4
    assert max(out["eig_abs_AK"]) < 1.0
    # Z_4 of Table 1's W is at least the sum of W and at most 4 W per axis
    assert all(w <= z for w, z in zip(TABLE1_HALFWIDTH, out["z_halfwidth"], strict=True))
    assert out["u_bar"] == pytest.approx(math.radians(25) - out["u_tightening_rad"])
    assert out["x_bar"]["lateral_error_m"] == pytest.approx(1.0 - out["z_halfwidth"][0])
    assert out["terminal_halfspaces"] > 8


def test_tube_command_rigorous_with_a_small_w(capsys) -> None:
    code = main(["tube", "--profile", "paper", "--speed", "22.2", "--json", "--tube",
                 "rigorous",
                 "--w-box", "0.0006", "0.001", "0.0004", "0.0006"])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["tube"] == "rigorous" and out["rpi_terms"] > 0 and 0 < out["rpi_alpha"] < 1


def test_tube_command_refuses_what_cannot_be(tmp_path, capsys) -> None:
    # the rigorous tube for the per-sample Table 1 W is empty (its minimal RPI set is wider
    # than the lane): refused, with the constraint named
    assert main(["tube", "--profile", "paper", "--speed", "22.2", "--tube", "rigorous"]) == 2
    assert "lateral_error_max_m" in capsys.readouterr().err
    f = tmp_path / "neg.toml"
    f.write_text("[vehicle]\nmass_kg = -5.0\n")
    assert main(["tube", "--profile", "paper", "--speed", "22.2", "--param", str(f)]) == 2
    assert "mass_kg" in capsys.readouterr().err
    assert main(["tube", "--profile", "paper", "--speed", "0"]) == 2
    assert "--speed" in capsys.readouterr().err
    assert main(["tube", "--profile", "paper", "--speed", "22.2", "--w-box", "0.1", "-0.1", "0",
                 "0"]) == 2
    assert "halfwidth" in capsys.readouterr().err


def test_a_profile_override_lays_the_file_over_that_profile(tmp_path) -> None:
    from controller.node.params import load_params, parse_params, profile_defaults

    text = '[mpc]\nprofile = "paper"\nhorizon = 6\n[lookahead]\nhorizon = 12\n'
    assert parse_params(text).profile == "paper"
    p = parse_params(text, profile="tubesteer")
    assert p.profile == "tubesteer" and p.mpc.horizon == 6 and p.lookahead.horizon == 12
    assert p.estimator == profile_defaults("tubesteer").estimator
    assert parse_params("[vehicle]\nmass_kg = 1300.0\n", profile="paper").profile == "paper"
    f = tmp_path / "car.toml"
    f.write_text(text)
    assert load_params(f, profile="tubesteer") == p
    # the file's own profile is still checked, and an unknown override refused
    with pytest.raises(ParamsError, match=r"mpc\.profile"):
        parse_params('[mpc]\nprofile = "fast"\n', profile="paper")
    with pytest.raises(ParamsError, match=r"mpc\.profile"):
        parse_params("", profile="fast")


def test_with_tube_takes_the_tubes_of_the_profile() -> None:
    from controller.law.mpc_config import TubeKind
    from controller.node.params import profile_defaults, with_tube

    tube = profile_defaults("tubesteer")
    assert with_tube(tube, None) is tube
    assert with_tube(tube, "rigorous").lookahead.tube is TubeKind.RIGOROUS
    assert with_tube(profile_defaults("paper"), TubeKind.NONE).mpc.tube is TubeKind.NONE
    with pytest.raises(ParamsError, match="tube paper: not a tube of the tubesteer profile"):
        with_tube(tube, "paper")
    with pytest.raises(ParamsError, match="tube probabilistic"):
        with_tube(profile_defaults("paper"), "probabilistic")


def test_variable_length_tuples_are_read_and_written() -> None:
    """The preview's points (any number of them) round-trip through a parameter file."""
    setup = parse_params('[mpc]\nprofile = "paper"\n[preview]\nmultipliers = [1.0, 2.5]\n'
                         "weights = [0.6, 0.4]\n")
    assert setup.preview.multipliers == (1.0, 2.5)
    assert setup.preview.weights == (0.6, 0.4)
    assert parse_params(dump_params(setup)) == setup
    with pytest.raises(ParamsError, match=r"preview.multipliers\[1\]: expected a number"):
        parse_params('[preview]\nmultipliers = [1.0, "x"]\nweights = [0.5, 0.5]\n')
    with pytest.raises(ParamsError, match=r"preview\.multipliers: expected a list"):
        parse_params("[preview]\nmultipliers = 3\n")
