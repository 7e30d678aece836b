"""Separate processes on a shared bus: plant, controller and recorder over udp_multicast.

The multicast never leaves the machine: everything runs inside a network namespace that the
test creates (``netns`` fixture), with only ``lo`` in it.
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from controller.law.path import ReferencePath
from controller.law.path_file import write_csv
from controller.node.params import load_params
from dbc.codec import load_database

pytestmark = [pytest.mark.bus, pytest.mark.timeout(180)]
ROOT = Path(__file__).resolve().parents[1]


def test_realtime_run_as_separate_processes_over_udp_multicast(netns, tmp_path: Path):
    out = tmp_path / "rt"
    # an earlier run's restarted controller's internals in the same directory are not this run's
    out.mkdir()
    (out / "internals.restarted.jsonl").write_text('{"mode": "ACTIVE"}\n' * 50)
    # a non-default horizon, set through the harness's --config, must reach the process
    config = tmp_path / "car.toml"
    config.write_text("[lookahead]\nhorizon = 12\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}
    proc = netns.popen([sys.executable, "-m", "hil", "run", "--scenario",
                        "paper_60kph_mu04_nominal", "--bus", "udp_multicast", "--realtime",
                        "--config", str(config), "--duration", "6", "--out", str(out)],
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    _, stderr = proc.communicate(timeout=170)
    assert proc.returncode == 0, stderr
    report = json.loads((out / "report.json").read_text())
    # 6 s of 20 ms commands from the controller process, recorded from a third process
    assert report["command_frames"] >= 250, report
    assert report["steering_limits_respected"]
    # never two commands back to back (the loop keeps at least half a period between cycles)
    assert report["min_command_spacing_s"] >= 0.009
    assert report["modes"].get("ACTIVE", 0) > 200, report["modes"]
    assert report["stayed_on_road"]
    # The emulated EPS checks each command's step against the time since the last one it took,
    # on its own clock of arrivals; the controller limits it against its own send times. A
    # command at the rate limit that the shared host delays in transport and the next one
    # delivered on time arrive closer than they were sent, and the EPS refuses the second (a
    # refusal holds the wheel: safe). The plant starts after the controller's first freshness
    # sync and refuses its commands until the next (at most 25 frames, before the driver
    # engages). So: nothing refused for any other reason, and refusals at the step limit rare
    # (none on a quiet host).
    rejected = dict(report["rejected_by_plant"])
    assert set(rejected) <= {"STEP_LIMIT", "NOT_SYNCHRONIZED"}, rejected
    assert rejected.get("NOT_SYNCHRONIZED", 0) <= load_database().sync_every("SteeringCommand")
    assert rejected.get("STEP_LIMIT", 0) <= 0.02 * report["command_frames"], rejected
    truth = (out / "truth.jsonl").read_text().splitlines()
    assert len(truth) >= 550
    # the file the controller process was started with, parsed back, and its plans
    written = load_params(out / "controller.toml")
    assert written.profile == "tubesteer" and written.lookahead.horizon == 12
    # authenticated with the run's own key, which is gone with the run
    assert written.secoc.key_file and not Path(written.secoc.key_file).exists()
    rows = [json.loads(line) for line in (out / "internals.jsonl").read_text().splitlines()]
    assert sum(report["modes"].values()) == len(rows) and not (
        out / "internals.restarted.jsonl").exists()
    plans = {len(r["nominal_inputs"]) for r in rows if r["mode"] == "ACTIVE"}
    assert plans == {12}, plans
    assert report["profile"] == "tubesteer" and report["controller"] == "robust"
    assert 0.0 <= report["hard_feasible_fraction"] <= 1.0


def test_a_controller_killed_and_restarted_is_taken_back_and_does_not_engage_by_itself(
        netns, tmp_path: Path):
    """The restart fault: the controller process killed (SIGKILL, no last frame) 2 s after the
    car's first frame and started again 0.3 s later. The EPS holds the wheel and returns it to
    centre; the restarted node continues its freshness (the EPS takes its frames at once: none
    refused as a replay) and, the driver still holding the switch, stays in
    STANDBY (EngageHeld) without ever enabling a command."""
    # a straight road: the car, left to the EPS's centred wheel, stays on it while the
    # restarted node starts (on the lane change it ran off the path first on a slow host)
    x = np.linspace(0.0, 400.0, 801)
    write_csv(ReferencePath.from_points(x, np.zeros_like(x)), tmp_path / "straight.csv")
    scenario = tmp_path / "restart.toml"
    scenario.write_text('name = "restart_on_a_straight"\ngroup = "check"\n'
                        'description = "The controller killed and restarted on a straight."\n'
                        'duration_s = 7.0\n[path]\nkind = "csv"\nfile = "straight.csv"\n'
                        '[initial]\nspeed_kmh = 60.0\n[driver]\nengage_at_s = 0.2\n'
                        '[[faults]]\nkind = "restart"\nat_s = 2.0\nduration_s = 0.3\n')
    out = tmp_path / "rt"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}
    proc = netns.popen([sys.executable, "-m", "hil", "run", "--scenario", str(scenario),
                        "--bus", "udp_multicast", "--realtime", "--duration", "7",
                        "--out", str(out)],
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    _, stderr = proc.communicate(timeout=170)
    assert proc.returncode == 0, stderr
    report = json.loads((out / "report.json").read_text())
    assert report["steering_limits_respected"]
    # only the first process's commands before the plant heard its sync (as in the test
    # above); a restarted node that reused its freshness would be refused as replays
    rejected = dict(report["rejected_by_plant"])
    assert not set(rejected) & {"MAC_FAILED", "REPLAYED"}, rejected
    assert rejected.get("NOT_SYNCHRONIZED", 0) <= load_database().sync_every("SteeringCommand")
    truth = [json.loads(line) for line in (out / "truth.jsonl").read_text().splitlines()]
    states = [state for state, _ in itertools.groupby(row["actuator_state"] for row in truth)]
    active = states.index(2)  # Active, then HoldOnTimeout, ReturnToCentre, Ready (released)
    assert states[active:active + 4] == [2, 3, 4, 1], states
    after = [json.loads(line) for line in
             (out / "internals.restarted.jsonl").read_text().splitlines()]
    assert after and not any(r["enabled"] for r in after)
    assert not any(r["mode"] in ("ACTIVE", "DEGRADED") for r in after)
    assert {r["reason"] for r in after if r["mode"] == "STANDBY"} == {"ENGAGE_HELD"}
    before = [json.loads(line) for line in (out / "internals.jsonl").read_text().splitlines()]
    assert any(r["mode"] == "ACTIVE" for r in before)


def test_a_restart_fault_is_refused_in_lockstep(tmp_path: Path):
    from hil.__main__ import main

    scenario = tmp_path / "restart.toml"
    scenario.write_text((ROOT / "hil" / "scenarios" / "paper_60kph_mu04_nominal.toml").read_text()
                        + '\n[[faults]]\nkind = "restart"\nat_s = 2.0\nduration_s = 0.3\n')
    assert main(["run", "--scenario", str(scenario), "--out", str(tmp_path / "o"),
                 "--duration", "1"]) == 2


def test_a_restart_fault_that_does_not_end_before_the_run_is_refused(tmp_path: Path):
    from hil.harness import RunSpec
    from hil.realtime import run_processes
    from hil.scenario import ScenarioError, load_scenario

    scenario = tmp_path / "restart.toml"
    scenario.write_text((ROOT / "hil" / "scenarios" / "paper_60kph_mu04_nominal.toml").read_text()
                        + '\n[[faults]]\nkind = "restart"\nat_s = 5.0\nduration_s = 0.3\n')
    short = replace(load_scenario(str(scenario)), duration_s=5.0)
    with pytest.raises(ScenarioError, match=r"restart fault ends at 5\.3 s"):
        run_processes(short, RunSpec("robust"), tmp_path / "o", "virtual")


@pytest.mark.parametrize("fault, external, words", [
    ('kind = "drop"\nmessages = ["PosePosition"]\nat_s = 2.0\nduration_s = 0.3',
     False, "drop needs a lockstep run"),
    ('kind = "solver"\nat_s = 2.0\nduration_s = 0.3', False, "solver needs a lockstep run"),
    ('kind = "restart"\nat_s = 2.0\nduration_s = 0.3', True, "--external-controller has none"),
])
def test_a_fault_a_real_time_run_does_not_apply_is_refused_not_left_out(
        tmp_path: Path, capsys, fault: str, external: bool, words: str):
    """The processes' bus has no injector between them: a scenario's bus or controller fault
    would silently not happen in real time; refused with one line, before any process starts."""
    from hil.__main__ import main

    scenario = tmp_path / "faulty.toml"
    scenario.write_text((ROOT / "hil" / "scenarios" / "paper_60kph_mu04_nominal.toml").read_text()
                        + f"\n[[faults]]\n{fault}\n")
    args = ["run", "--scenario", str(scenario), "--out", str(tmp_path / "o"), "--realtime",
            "--bus", "virtual", "--duration", "5"]
    assert main([*args, *(["--external-controller"] if external else [])]) == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1 and "Traceback" not in err, err
    assert not (tmp_path / "o" / "traffic.mcap").exists()

