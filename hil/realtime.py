"""Real-time runs with the nodes as separate processes on a shared bus.

``python -m hil run --bus SPEC --realtime`` starts ``python -m controller run`` and
``python -m plant_emulator run --realtime`` as their own processes on the bus named by SPEC
(SocketCAN ``vcan0``/``can0``, or ``udp_multicast`` inside a network namespace), and records the
bus from this process. ``--external-controller`` starts only the plant and the recorder, for a
controller on an in-car computer wired to the same bus.

The plant's ground truth comes back through its side channel (a JSON-lines file), the
controller's internals through ``--internals`` (JSON lines); neither goes on the vehicle bus.
"""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import fields, replace
from pathlib import Path

import can

from controller.law.path_file import write_csv
from controller.node.authentication import SecOcParams
from controller.node.params import ControllerParams, dump_params
from dbc.bus import open_bus
from dbc.codec import VehicleDatabase, load_database
from dbc.secoc import read_key, write_key
from hil.faults import REALTIME_KINDS, Fault
from hil.harness import RunData, RunSpec, add_run_metadata, controller_setup, driven_scenario
from hil.recorder import Recorder
from hil.scenario import Scenario, ScenarioError
from plant_emulator.config import dump_plant_config
from plant_emulator.ground_truth import GroundTruth


class BusOpenError(RuntimeError):
    """The shared bus cannot be opened (a bad spec, no such interface); nothing was started."""


def plant_toml(scenario: Scenario) -> str:
    """The scenario's plant as the plant process reads it: every table, the start pose and
    the driver's route as hil.scenario resolved them (:func:`dump_plant_config`)."""
    return f"# plant tables of {scenario.source}\n" + dump_plant_config(scenario.plant)


def controller_toml(setup: ControllerParams, spec: RunSpec) -> str:
    """The parameter file that gives the controller process the run's settings: all of them
    (:func:`controller.node.params.dump_params`), so that the process runs what lockstep would."""
    return f"# controller settings of a {spec.run_id} run\n" + dump_params(setup)


def write_inputs(scenario: Scenario, spec: RunSpec, out_dir: Path,
                 setup: ControllerParams | None = None,
                 key_file: Path | None = None) -> dict[str, Path]:
    """The files the node processes start from (path, plant tables, controller parameters,
    which name ``key_file`` as the controller's key if given)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {"path": out_dir / "path.csv", "plant": out_dir / "plant.toml",
             "config": out_dir / "controller.toml"}
    write_csv(scenario.path, files["path"], [f"reference path of {scenario.name}"])
    files["plant"].write_text(plant_toml(scenario))
    run_setup = controller_setup(scenario, spec, setup)
    if key_file is not None:
        run_setup = replace(run_setup, secoc=SecOcParams(
            key_file=str(key_file), freshness_file=str(key_file.with_name("freshness")),
            accepted_file=str(key_file.with_name("accepted"))))
    files["config"].write_text(controller_toml(run_setup, spec))
    return files


def run_processes(scenario: Scenario, spec: RunSpec, out_dir: Path, bus_spec: str, *,
                  setup: ControllerParams | None = None, external_controller: bool = False,
                  start_timeout_s: float = 120.0) -> RunData:
    """Run the scenario in real time with the nodes as processes; record to ``out_dir``.
    ``setup`` is the controller's base parameters (a config file's; default the profile's).
    A bus that cannot be opened raises :class:`BusOpenError` before any file is written."""
    db = load_database()
    scenario = driven_scenario(scenario, spec)
    # the processes' bus has no injector between them: a fault this harness does not apply
    # is refused, never silently left out
    lockstep_only = sorted({f.kind for f in scenario.faults if f.kind not in REALTIME_KINDS})
    if lockstep_only:
        raise ScenarioError(f"{scenario.name}: the fault {', '.join(lockstep_only)} needs a "
                            f"lockstep run (hil run without --realtime); a real-time run "
                            f"applies only {', '.join(REALTIME_KINDS)}")
    for fault in scenario.faults:
        if fault.kind == "restart" and external_controller:
            raise ScenarioError(f"{scenario.name}: the restart fault kills and starts again the "
                                f"harness's own controller, and --external-controller has none")
        if fault.kind == "restart" and fault.end_s >= scenario.duration_s:
            raise ScenarioError(f"{scenario.name}: the restart fault ends at {fault.end_s:g} s, "
                                f"not before the run does ({scenario.duration_s:g} s)")
    try:
        bus = open_bus(bus_spec)
    except (ValueError, OSError, ImportError, can.CanError) as exc:
        raise BusOpenError(str(exc)) from None
    try:
        # a fresh key per run, readable by this user only and gone with the run, each node's
        # freshness files beside it (so a restarted controller continues its freshness and
        # refuses what it took before); a controller of the user's
        # own (--external-controller) has none, and the EPS then checks none
        with tempfile.TemporaryDirectory(prefix="tubesteer-key-") as keys:
            key_file = None if external_controller else Path(keys) / "secoc.key"
            if key_file is not None:
                write_key(key_file)
            return _record_processes(scenario, spec, out_dir, bus, bus_spec, db, setup,
                                     external_controller, start_timeout_s, key_file)
    finally:
        bus.shutdown()


def _record_processes(scenario: Scenario, spec: RunSpec, out_dir: Path, bus: can.BusABC,
                      bus_spec: str, db: VehicleDatabase, setup: ControllerParams | None,
                      external_controller: bool, start_timeout_s: float,
                      key_file: Path | None) -> RunData:
    """:func:`run_processes` on the open ``bus`` (its caller shuts it down)."""
    files = write_inputs(scenario, spec, out_dir, setup, key_file)
    path_file, plant_file, config_file = files["path"], files["plant"], files["config"]
    truth_file, internals_file = out_dir / "truth.jsonl", out_dir / "internals.jsonl"
    data = RunData(scenario, spec, recording=out_dir / "traffic.mcap",
                   setup=controller_setup(scenario, spec, setup),
                   key=None if key_file is None else read_key(key_file))
    py = [sys.executable, "-m"]
    # the recorder listens before any node speaks, so that nothing sent goes unrecorded
    recorder = Recorder(data.recording, db)
    add_run_metadata(recorder, scenario)
    recorder.add_metadata("run", {"controller": "external" if external_controller
                                  else spec.label, "mode": "realtime", "bus": bus_spec})
    plant_started = _FirstFrom(db, "Plant")
    notifier = can.Notifier(bus, [recorder, plant_started])
    controller = None
    controller_err: list[str] = []
    failure: str | None = None
    restart = None if external_controller else next(
        (f for f in scenario.faults if f.kind == "restart"), None)
    restarter: _Restarter | None = None
    restarted = out_dir / "internals.restarted.jsonl"
    restarted.unlink(missing_ok=True)  # an earlier run's, in the same directory

    def start_controller(internals: Path) -> tuple[subprocess.Popen, list[str]]:
        proc = subprocess.Popen(
            [*py, "controller", "run", "--bus", bus_spec, "--path", str(path_file),
             "--config", str(config_file), "--speeds", f"{scenario.speed_mps:.2f}",
             "--internals", str(internals)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        return proc, _wait_for_line(proc, "prepared", start_timeout_s)

    try:
        if not external_controller:
            controller, controller_err = start_controller(internals_file)
            if restart is not None:
                restarter = _Restarter(controller, restart, plant_started.seen,
                                       lambda: start_controller(restarted))
                restarter.start()
        plant = subprocess.run(
            [*py, "plant_emulator", "run", "--bus", bus_spec, "--scenario", str(plant_file),
             "--realtime", "--duration", str(scenario.duration_s), "--truth", str(truth_file),
             *(["--key-file", str(key_file),
                "--freshness-file", str(key_file.with_name("plant.freshness")),
                "--accepted-file", str(key_file.with_name("plant.accepted"))]
               if key_file is not None else [])],
            capture_output=True, text=True, timeout=scenario.duration_s * 3 + 30)
        if plant.returncode != 0:
            failure = f"plant emulator failed: {plant.stderr.strip()}"
        else:
            summary = json.loads(plant.stdout.strip().splitlines()[-1])
            data.plant_rejections = summary.get("rejections", {})
        time.sleep(0.1)  # the last frames in flight
    finally:
        if restarter is not None:
            restarter.plant_done.set()  # a restart not due yet is not carried out
            restarter.join()
            failure = failure or restarter.failure
            if restarter.restarted is not None:
                controller, controller_err = restarter.restarted
            elif restarter.killed:
                controller = None  # killed by the fault and not started again: no summary
        if controller is not None:
            failure = _stop_controller(controller, data, controller_err) or failure
        notifier.stop()
        recorder.close()
    if failure is not None:
        raise RuntimeError(failure)
    names = {f.name for f in fields(GroundTruth)}
    for line in truth_file.read_text().splitlines():
        row = json.loads(line)
        data.truth.append(GroundTruth(**{k: row[k] for k in names}))
    data.frames_recorded = recorder.stats.frames_recorded
    data.frames_sent = data.frames_recorded
    parts = [internals_file, *([restarted] if restarted.exists() else [])]
    for part in parts:  # the restarted process's after the first's
        if part.exists():
            data.internals += [json.loads(line) for line in part.read_text().splitlines()]
    return data


class _FirstFrom(can.Listener):
    """Sets ``seen`` when the first frame of a message ``sender`` sends arrives: the plant's
    time zero, as the bus sees it."""

    def __init__(self, db: VehicleDatabase, sender: str) -> None:
        self._ids = {m.frame_id for m in db.messages if sender in m.senders}
        self.seen = threading.Event()

    def on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id in self._ids:
            self.seen.set()


class _Restarter(threading.Thread):
    """The ``restart`` fault of a real-time run: ``fault.at_s`` after the plant's first frame on
    the bus the controller process is killed (SIGKILL: no last frame, as a crash), and
    ``fault.duration_s`` later started again with the same configuration (its key and freshness
    file included). Nothing is done once ``plant_done`` is set (the plant has ended). The run's
    controller counts are then the restarted process's (the killed one leaves no summary)."""

    def __init__(self, controller: subprocess.Popen, fault: Fault,
                 plant_started: threading.Event,
                 start: Callable[[], tuple[subprocess.Popen, list[str]]]) -> None:
        super().__init__(daemon=True)
        self._controller, self._fault, self._plant_started, self._start = (
            controller, fault, plant_started, start)
        self.plant_done = threading.Event()
        self.killed = False
        self.restarted: tuple[subprocess.Popen, list[str]] | None = None
        self.failure: str | None = None

    def run(self) -> None:
        deadline = time.monotonic() + 60.0
        while not self._plant_started.wait(timeout=0.05):
            if self.plant_done.is_set() or time.monotonic() > deadline:
                self.failure = "restart fault: the plant sent nothing"
                return
        if self.plant_done.wait(self._fault.at_s):
            return
        self._controller.kill()
        self._controller.wait()
        self.killed = True
        if self.plant_done.wait(self._fault.duration_s):
            return
        try:
            self.restarted = self._start()
        except RuntimeError as exc:
            self.failure = f"restart fault: {exc}"


def _stop_controller(controller: subprocess.Popen, data: RunData,
                     err_lines: list[str]) -> str | None:
    """SIGTERM the controller process and read its summary; a failure as text, else None."""
    if controller.poll() is None:
        controller.send_signal(signal.SIGTERM)
    try:
        controller.wait(timeout=10)
    except subprocess.TimeoutExpired:
        controller.kill()
        controller.wait()
    out = controller.stdout.read() if controller.stdout is not None else ""
    if controller.returncode not in (0, -signal.SIGTERM):
        return f"controller node failed ({controller.returncode}): {''.join(err_lines).strip()}"
    if out.strip():
        summary = json.loads(out.strip().splitlines()[-1])
        data.controller_counts = {**summary.get("counts", {}),
                                  "missed_deadlines": summary["missed_deadlines"]}
        data.controller_rejections = summary.get("rejected", {})
    return None


def _wait_for_line(proc: subprocess.Popen, marker: str, timeout_s: float) -> list[str]:
    """Wait until the process prints a line containing ``marker`` on stderr (with a timeout
    that holds even if the process hangs silently: a thread reads the lines). Returns the list
    the thread keeps appending stderr to, for the error message if the process fails later."""
    assert proc.stderr is not None
    lines: queue.Queue[str] = queue.Queue()
    everything: list[str] = []

    def pump() -> None:
        for line in proc.stderr:
            everything.append(line)
            lines.put(line)
        lines.put("")

    threading.Thread(target=pump, daemon=True).start()
    deadline = time.monotonic() + timeout_s
    seen: list[str] = []
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            break
        if marker in line:
            return everything
        if not line and proc.poll() is not None:
            raise RuntimeError(f"controller node exited ({proc.returncode}) before it was ready: "
                               f"{''.join(seen).strip()}")
        seen.append(line)
    proc.kill()
    proc.wait()
    raise RuntimeError(f"controller node not ready after {timeout_s} s")
