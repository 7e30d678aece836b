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
import signal
import subprocess
import sys
import time
from dataclasses import fields
from pathlib import Path
from typing import Any

import can

from controller.path import write_csv
from dbc.bus import open_bus
from dbc.codec import load_database
from hil.harness import RunData, RunSpec
from hil.recorder import Recorder
from hil.scenario import Scenario
from plant_emulator.node import GroundTruth


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(float(value)) if isinstance(value, float) else str(value)
    return json.dumps(str(value))


def plant_toml(scenario: Scenario) -> str:
    """The plant tables of the scenario, with the start pose resolved, as TOML."""
    import tomllib

    doc = tomllib.loads(scenario.text) if scenario.text else {}
    init = scenario.plant.initial
    initial = {k: v for k, v in doc.get("initial", {}).items()
               if k not in ("x_m", "y_m", "yaw_deg", "yaw_rad")}
    initial.update({"x_m": init.x_m, "y_m": init.y_m, "yaw_rad": init.yaw_rad})
    doc["initial"] = initial
    lines = [f"# plant tables of {scenario.source}"]
    for table in ("vehicle", "road", "actuator", "sensors", "initial", "driver"):
        if table in doc:
            lines.append(f"\n[{table}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in doc[table].items()]
    return "\n".join(lines) + "\n"


def run_processes(scenario: Scenario, spec: RunSpec, out_dir: Path, bus_spec: str, *,
                  external_controller: bool = False, start_timeout_s: float = 60.0) -> RunData:
    """Run the scenario in real time with the nodes as processes; record to ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    db = load_database()
    path_file, plant_file = out_dir / "path.csv", out_dir / "plant.toml"
    truth_file, internals_file = out_dir / "truth.jsonl", out_dir / "internals.jsonl"
    write_csv(scenario.path, path_file, [f"reference path of {scenario.name}"])
    plant_file.write_text(plant_toml(scenario))
    data = RunData(scenario, spec, recording=out_dir / "traffic.mcap")
    py = [sys.executable, "-m"]
    controller = None
    if not external_controller:
        controller = subprocess.Popen(
            [*py, "controller", "run", "--bus", bus_spec, "--path", str(path_file),
             "--tube", spec.tube_kind.value, "--speeds", f"{scenario.speed_mps:.2f}",
             "--internals", str(internals_file)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _wait_for_line(controller, "prepared", start_timeout_s)
    recorder = Recorder(data.recording, db)
    recorder.add_metadata("scenario", {"name": scenario.name, "toml": scenario.text})
    recorder.add_metadata("run", {"controller": "external" if external_controller
                                  else spec.label, "mode": "realtime", "bus": bus_spec})
    bus = open_bus(bus_spec)
    notifier = can.Notifier(bus, [recorder])
    try:
        plant = subprocess.run(
            [*py, "plant_emulator", "run", "--bus", bus_spec, "--scenario", str(plant_file),
             "--realtime", "--duration", str(scenario.duration_s), "--truth", str(truth_file)],
            capture_output=True, text=True, timeout=scenario.duration_s * 3 + 30)
        if plant.returncode != 0:
            raise RuntimeError(f"plant emulator failed: {plant.stderr.strip()}")
        time.sleep(0.1)  # the last frames in flight
    finally:
        if controller is not None:
            controller.send_signal(signal.SIGTERM)
            try:
                out, err = controller.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                controller.kill()
                out, err = controller.communicate()
            if controller.returncode not in (0, -signal.SIGTERM):
                raise RuntimeError(f"controller node failed ({controller.returncode}): {err}")
            if out.strip():
                summary = json.loads(out.strip().splitlines()[-1])
                data.controller_counts = {**summary.get("counts", {}),
                                          "missed_deadlines": summary["missed_deadlines"]}
                data.controller_rejections = summary.get("rejected", {})
        notifier.stop()
        bus.shutdown()
        recorder.close()
    names = {f.name for f in fields(GroundTruth)}
    for line in truth_file.read_text().splitlines():
        row = json.loads(line)
        data.truth.append(GroundTruth(**{k: row[k] for k in names}))
    data.frames_recorded = recorder.stats.frames_recorded
    data.frames_sent = data.frames_recorded
    if internals_file.exists():
        data.internals = [json.loads(line) for line in internals_file.read_text().splitlines()]
    return data


def _wait_for_line(proc: subprocess.Popen, marker: str, timeout_s: float) -> None:
    """Wait until the process prints a line containing ``marker`` on stderr."""
    deadline = time.monotonic() + timeout_s
    assert proc.stderr is not None
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if marker in line:
            return
        if not line and proc.poll() is not None:
            raise RuntimeError(f"controller node exited ({proc.returncode}) before it was ready: "
                               f"{proc.stderr.read()}")
    proc.kill()
    raise RuntimeError(f"controller node not ready after {timeout_s} s")

