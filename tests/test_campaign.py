"""``python -m hil campaign``: the spec, the plan of runs, a campaign on a LocalCluster, resuming.

The spec tests need neither Dask nor a run; the campaign test starts a LocalCluster of two
worker processes for three 2 s runs (about 15 s here, most of it the workers' start-up).
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hil import campaign
from hil.campaign import run_case
from hil.campaign_spec import SpecError, parse_spec, plan
from hil.scenario import ScenarioError, load_scenario, with_values

BASE = 'base = "check_step_1m_60kph"\n'


def _spec(body: str, head: str = BASE):
    return parse_spec(head + body, "test.toml")


def _refused(body: str, *needles: str, head: str = BASE) -> str:
    with pytest.raises(SpecError) as err:
        _spec(body, head)
    message = str(err.value)
    assert "\n" not in message
    for needle in needles:
        assert needle in message, message
    return message


# --- the spec -------------------------------------------------------------------------------


def test_the_defaults_are_one_tubesteer_robust_run_of_the_base():
    s = _spec("")
    assert (s.name, s.profiles, s.controllers, s.runs, s.seed) == (
        "test", ("tubesteer",), ("robust",), 1, 0)
    assert s.base.name == "check_step_1m_60kph" and s.vary == ()
    (case,) = plan(s)
    assert (case.run, case.grid, case.profile, case.controller) == (0, 0, "tubesteer", "robust")


def test_each_distribution_draws_within_its_law_from_the_seed():
    s = _spec('runs = 400\nseed = 5\n[vary]\n'
              '"road.friction" = { uniform = [0.5, 0.8] }\n'
              '"initial.speed_kmh" = { normal = [80.0, 3.0] }\n'
              '"road.bank_tan" = { choice = [0.0, 0.05, 0.1] }\n')
    cases = plan(s)
    assert len(cases) == 400
    mu = np.array([c.values["road.friction"] for c in cases])
    speed = np.array([c.values["initial.speed_kmh"] for c in cases])
    bank = [c.values["road.bank_tan"] for c in cases]
    assert mu.min() >= 0.5 and mu.max() <= 0.8 and mu.std() > 0.07
    assert abs(speed.mean() - 80.0) < 0.5 and 2.6 < speed.std() < 3.4
    assert set(bank) == {0.0, 0.05, 0.1}
    # each run its own sensor seed; the same spec plans the same runs
    assert len({c.seed for c in cases}) == 400
    assert [c.key for c in plan(s)] == [c.key for c in cases]
    # a run's draws depend on (seed, run) alone: more runs keep the runs made
    more = plan(_spec('runs = 401\nseed = 5\n[vary]\n'
                      '"road.friction" = { uniform = [0.5, 0.8] }\n'
                      '"initial.speed_kmh" = { normal = [80.0, 3.0] }\n'
                      '"road.bank_tan" = { choice = [0.0, 0.05, 0.1] }\n'))
    assert [c.key for c in more[:400]] == [c.key for c in cases]
    other = plan(_spec('runs = 400\nseed = 6\n[vary]\n'
                       '"road.friction" = { uniform = [0.5, 0.8] }\n'
                       '"initial.speed_kmh" = { normal = [80.0, 3.0] }\n'
                       '"road.bank_tan" = { choice = [0.0, 0.05, 0.1] }\n'))
    assert other[0].values != cases[0].values


def test_grids_combine_as_a_product_and_share_the_draws():
    s = _spec('runs = 2\nprofiles = ["tubesteer", "paper"]\n'
              'controllers = ["robust", "conventional"]\n[vary]\n'
              '"road.friction" = { grid = [0.4, 0.6, 1.0] }\n'
              'controller.lookahead.weights.input_weight = { grid = [3, 10] }\n'
              '"vehicle.mass_kg" = { uniform = [1100.0, 1500.0] }\n')
    assert s.grid_points == 6 and s.rows == 2 * 6 * 2 * 2
    cases = plan(s)
    assert len(cases) == s.rows and len({c.key for c in cases}) == s.rows
    points = {(c.values["road.friction"], c.values["controller.lookahead.weights.input_weight"])
              for c in cases}
    assert points == {(mu, w) for mu in (0.4, 0.6, 1.0) for w in (3, 10)}
    # every grid point, profile and controller of a run meets the same car and noise
    for run in (0, 1):
        mine = [c for c in cases if c.run == run]
        assert len({c.values["vehicle.mass_kg"] for c in mine}) == 1
        assert len({c.seed for c in mine}) == 1
    assert cases[0].values["vehicle.mass_kg"] != cases[-1].values["vehicle.mass_kg"]


def test_a_varied_controller_key_reaches_the_controller_config():
    s = _spec('[vary]\n"controller.lookahead.weights.input_weight" = { grid = [10.0] }\n'
              '"controller.mpc.weights.input_weight" = { grid = [2.0] }\n')
    (case,) = plan(s)
    setup = campaign.case_setup(case.config, case.values, "tubesteer")
    assert setup.lookahead.weights.input_weight == 10.0
    assert setup.mpc.weights.input_weight == 2.0
    assert campaign.case_setup({}, {"road.friction": 0.5}, "paper") is None


def test_a_varied_scenario_key_reaches_the_plant_and_the_seed_the_sensors():
    s = _spec('duration_s = 2.5\n[vary]\n"road.friction" = { grid = [0.45] }\n'
              '"initial.speed_kmh" = { grid = [70.0] }\n"vehicle.mass_kg" = { grid = [1200] }\n')
    (case,) = plan(s)
    sc = campaign.case_scenario(case)
    assert sc.duration_s == 2.5
    assert sc.plant.road.friction == 0.45 and sc.plant.vehicle.mass_kg == 1200
    assert sc.speed_mps == pytest.approx(70.0 / 3.6)
    assert sc.plant.sensors.seed == case.seed


def test_with_values_replaces_a_key_of_the_same_field_and_names_a_bad_one():
    base = load_scenario("paper_60kph_mu04_nominal")
    fast = with_values(base, {"initial.speed_mps": 20.0})
    assert fast.speed_mps == 20.0 and fast.duration_s == base.duration_s
    with pytest.raises(ScenarioError, match=r"nope\.x: not a scenario key"):
        with_values(base, {"nope.x": 1.0})
    with pytest.raises(ScenarioError, match=r"friction = 7\.0"):
        with_values(base, {"road.friction": 7.0})


@pytest.mark.parametrize(("body", "needles"), [
    # a bad key
    ('[vary]\n"road.fricton" = { uniform = [0.5, 0.8] }\n', ('vary."road.fricton"', "unknown")),
    ('[vary]\n"tyres.mu" = { uniform = [0.5, 0.8] }\n', ('vary."tyres.mu"', "not a key")),
    ('[vary]\n"controller.lookahead.weights.nope" = { grid = [1.0] }\n',
     ('vary."controller.lookahead.weights.nope"', "unknown key")),
    ('[vary]\n"sensors.seed" = { grid = [1, 2] }\n', ('vary."sensors.seed"', "seed")),
    ('[vary]\n"road.friction" = 0.5\n', ('vary."road.friction"', "want a table")),
    # a bad distribution
    ('[vary]\n"road.friction" = { lognormal = [0.5, 0.8] }\n', ('vary."road.friction"',
                                                                 "uniform, normal, choice")),
    ('[vary]\n"road.friction" = { uniform = [0.5, 0.8], grid = [1.0] }\n',
     ('vary."road.friction"',)),
    # a bad value
    ('[vary]\n"road.friction" = { uniform = [0.8, 0.5] }\n', ('vary."road.friction"', "low <")),
    ('[vary]\n"road.friction" = { uniform = [0.5] }\n', ('vary."road.friction"', "two finite")),
    ('[vary]\n"road.friction" = { normal = [0.6, -0.1] }\n', ('vary."road.friction"', "> 0")),
    ('[vary]\n"road.friction" = { uniform = [0.5, 3.0] }\n', ('vary."road.friction" = 3',
                                                               "(0, 2]")),
    ('[vary]\n"road.bank_tan" = { choice = [0.0, "steep"] }\n', ('vary."road.bank_tan"',
                                                                  "one kind")),
    ('[vary]\n"road.bank_tan" = { choice = [] }\n', ('vary."road.bank_tan"', "non-empty")),
    ('[vary]\n"controller.lookahead.weights.input_weight" = { grid = [-1.0] }\n',
     ('vary."controller.lookahead.weights.input_weight" = -1',)),
    # the spec's own keys
    ("runs = 0\n", ("runs",)),
    ('profiles = ["fast"]\n', ("profiles",)),
    ('controllers = "robust"\n', ("controllers",)),
    ("seed = -1\n", ("seed",)),
    ("duration_s = 0\n", ("duration_s",)),
    ("mystery = 1\n", ("mystery", "unknown key")),
    ('config = "no_such.toml"\n', ("config", "cannot read")),
])
def test_a_bad_spec_is_refused_naming_the_key(body: str, needles: tuple[str, ...]):
    _refused(body, *needles)


def test_a_bad_base_is_refused_naming_it():
    _refused("", "base", "required", head="")
    _refused("", "base", "no scenario", head='base = "no_such_scenario"\n')


def test_the_base_and_the_config_are_found_beside_the_spec(tmp_path: Path):
    (tmp_path / "road.toml").write_text(load_scenario("check_step_1m_60kph").text)
    (tmp_path / "ctl.toml").write_text("[lookahead.weights]\ninput_weight = 7.0\n")
    spec = tmp_path / "c.toml"
    spec.write_text('base = "road.toml"\nconfig = "ctl.toml"\n')
    s = campaign.load_spec(spec)
    assert s.name == "c" and s.base.source == str(tmp_path / "road.toml")
    (case,) = plan(s)
    assert campaign.case_setup(case.config, case.values, "tubesteer").lookahead.weights \
        .input_weight == 7.0


# --- the command ----------------------------------------------------------------------------


def _main(argv: list[str]) -> int:
    from hil.__main__ import main

    return main(["campaign", *argv])


def test_a_bad_spec_or_argument_exits_2_with_one_line(tmp_path: Path, capsys):
    spec = tmp_path / "bad.toml"
    spec.write_text(BASE + '[vary]\n"road.friction" = { uniform = [0.8, 0.5] }\n')
    assert _main([str(spec), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and 'vary."road.friction"' in err
    spec.write_text(BASE)
    assert _main([str(spec), "--out", str(tmp_path / "o"), "--workers", "0"]) == 2
    assert "--workers 0" in capsys.readouterr().err
    assert _main([str(tmp_path / "none.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_without_dask_it_says_how_to_install_it(tmp_path: Path, capsys, monkeypatch):
    spec = tmp_path / "c.toml"
    spec.write_text(BASE)
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed fails
    assert _main([str(spec), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'tubesteer[campaign]'" in err


def test_a_run_that_raises_is_a_failed_row():
    (case,) = plan(_spec('[vary]\n"road.friction" = { grid = [0.5] }\n'))
    bad = replace(case, values={"road.friction": -1.0})
    row = run_case(bad)
    assert row["status"] == "failed" and row["key"] == case.key
    assert row["error"].startswith("ScenarioError:") and "friction" in row["error"]
    assert "max_abs_e_y_m" not in row


def test_a_campaign_on_a_local_cluster_writes_its_rows_and_a_rerun_skips_them(
        tmp_path: Path, capsys):
    pq = pytest.importorskip("pyarrow.parquet")
    pytest.importorskip("distributed")
    spec = tmp_path / "mu.toml"
    # seed 9 draws friction 0.597, -0.124 (refused by the plant: a failed run), 0.502
    spec.write_text('name = "mu"\n' + BASE + 'runs = 3\nseed = 9\nduration_s = 2.0\n'
                    '[vary]\n"road.friction" = { normal = [0.5, 0.4] }\n')
    out = tmp_path / "out"
    assert _main([str(spec), "--out", str(out), "--workers", "2"]) == 0
    captured = capsys.readouterr()
    assert "3/3 runs" in captured.err and "ETA" in captured.err
    table = pq.read_table(out / "results.parquet")
    rows = table.to_pylist()
    assert [r["run"] for r in rows] == [0, 1, 2]
    for column in ("key", "seed", "road.friction", "status", "error", "profile", "controller",
                   "max_abs_e_y_m", "rms_e_y_m", "max_abs_a_y_mps2", "time_above_0p4g_s",
                   "path_time_above_0p4g_s", "hard_feasible_fraction",
                   "steering_limits_respected", "max_abs_command_deg", "solve_time_s.p99"):
        assert column in table.column_names, column
    assert [r["status"] for r in rows] == ["ok", "failed", "ok"]
    assert "friction" in rows[1]["error"] and rows[1]["max_abs_e_y_m"] is None
    assert len({r["seed"] for r in rows}) == 3
    ok = rows[0]
    assert ok["road.friction"] == pytest.approx(0.597, abs=1e-3) and ok["friction"] == \
        ok["road.friction"]
    # the commands were judged as sent on the bus, though nothing was recorded
    assert 0.0 < ok["max_abs_command_deg"] <= 25.0 and ok["steering_limits_respected"]
    # lockstep is deterministic: the same run made here gives the same metrics
    again = run_case(plan(campaign.load_spec(spec))[0])
    assert again["max_abs_e_y_m"] == ok["max_abs_e_y_m"]
    assert again["time_above_0p4g_s"] == ok["time_above_0p4g_s"]
    report = (out / "report.md").read_text()
    assert "# Campaign mu" in report and "| tubesteer | robust | 2 | 1 |" in report
    assert "1 x failed" in report
    # the figures: each metric's distribution, and max abs e_y against the varied friction
    figures = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert figures == ["max_abs_e_y_m_histogram.png", "max_abs_e_y_m_vs_road_friction.png",
                       "time_above_0p4g_s_histogram.png"]
    assert all(f"(figures/{name})" in report for name in figures)
    journal = (out / "runs.jsonl").read_text().splitlines()
    assert sorted(json.loads(line)["status"] for line in journal) == ["failed", "ok", "ok"]
    # the rerun skips the three (the failed one raises again), without a cluster
    assert _main([str(spec), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "3 done before" in captured.err and "no cluster" in captured.out
    assert len((out / "runs.jsonl").read_text().splitlines()) == 3
    assert pq.read_table(out / "results.parquet").to_pylist() == rows


def test_the_packaged_campaign_is_found_by_name():
    spec = campaign.load_spec("robustness_paper")
    assert spec.name == "robustness_paper" and spec.profiles == ("tubesteer", "paper")
    assert {v.key for v in spec.vary} == {"vehicle.mass_kg", "road.friction", "road.bank_tan",
                                         "initial.speed_kmh"}
    assert len(plan(spec)) == spec.runs * 2 * 4  # two speeds, two profiles, two controllers


def test_record_keeps_each_run_s_recording(tmp_path: Path, capsys):
    pytest.importorskip("pyarrow.parquet")
    pytest.importorskip("distributed")
    from hil.mcap_reader import iter_frames

    spec = tmp_path / "rec.toml"
    spec.write_text('name = "rec"\n' + BASE + 'runs = 2\nduration_s = 1.0\n')
    out = tmp_path / "out"
    assert _main([str(spec), "--out", str(out), "--workers", "1", "--record"]) == 0
    rows = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    assert len(rows) == 2
    for row in rows:
        recording = Path(row["recording"])
        assert recording == out.resolve() / "recordings" / row["key"] / "traffic.mcap"
        assert len(list(iter_frames(recording))) > 300  # 1 s of the bus
    assert "2 recorded" in (out / "report.md").read_text()


def test_every_packaged_campaign_is_a_valid_spec():
    from hil.campaign_spec import packaged_campaigns

    names = packaged_campaigns()
    assert {"robustness_paper", "quantile_at_the_friction_limit"} <= set(names)
    for name in names:
        spec = campaign.load_spec(name)
        assert spec.name == name and plan(spec)


def test_a_config_on_the_command_line_is_laid_over_the_spec_s(tmp_path: Path, capsys):
    """``--config`` merges into the spec's own config (its keys win) and tells the runs apart,
    so that a directory resumed with another config runs them again."""
    (tmp_path / "ctl.toml").write_text("[lookahead.weights]\ninput_weight = 7.0\n"
                                       "[lookahead]\nhorizon = 40\n")
    (tmp_path / "over.toml").write_text("[lookahead.weights]\ninput_weight = 3.0\n")
    spec = tmp_path / "c.toml"
    spec.write_text(BASE + 'config = "ctl.toml"\n')
    own = campaign.load_spec(spec)
    over = campaign.with_config(own, str(tmp_path / "over.toml"))
    setup = campaign.case_setup(over.config, {}, "tubesteer")
    assert setup.lookahead.weights.input_weight == 3.0 and setup.lookahead.horizon == 40
    assert plan(own)[0].key != plan(over)[0].key
    assert over.text.startswith(f"# run with --config {tmp_path / 'over.toml'}\n")
    # a bad file, or one that cannot be laid over the spec's, exits 2 naming --config
    (tmp_path / "bad.toml").write_text("[lookahead]\nroad_yaw_acceleration = false\n")
    assert _main([str(spec), "--out", str(tmp_path / "o"), "--config",
                  str(tmp_path / "bad.toml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--config" in err and "road_yaw_acceleration" in err
    assert _main([str(spec), "--out", str(tmp_path / "o"), "--config",
                  str(tmp_path / "none.toml")]) == 2
    assert "--config" in capsys.readouterr().err


def test_one_profile_of_a_campaign_runs_alone_with_the_same_keys(tmp_path: Path, capsys):
    whole = _spec('profiles = ["tubesteer", "paper"]\ncontrollers = ["robust", "conventional"]\n')
    alone = campaign.with_profile(whole, "tubesteer")
    keys = {c.key for c in plan(whole) if c.profile == "tubesteer"}
    assert {c.key for c in plan(alone)} == keys and len(keys) == 2
    # a config for the tubesteer profile alone is taken once the paper profile is left out
    cfg = tmp_path / "tubesteer_only.toml"
    cfg.write_text("[lookahead]\nroad_yaw_acceleration = true\nhorizon = 40\n"
                   "[estimator]\nroad_yaw_acceleration = true\n")
    with pytest.raises(SpecError, match=r"--config.*paper profile"):
        campaign.with_config(whole, str(cfg))
    assert campaign.case_setup(campaign.with_config(alone, str(cfg)).config, {},
                               "tubesteer").lookahead.horizon == 40
    spec = tmp_path / "c.toml"
    spec.write_text(BASE)
    assert _main([str(spec), "--out", str(tmp_path / "o"), "--profile", "paper"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--profile paper" in err
