"""The deployment, end to end: the wheel built from this checkout, installed into a fresh venv,
its ``tubesteer-controller`` started as the systemd unit starts it (the unit's ExecStart, a
test-made NOTIFY_SOCKET, WATCHDOG_USEC), on udp_multicast inside a test-made network namespace,
against the emulated car (``hil run --realtime --external-controller``) whose driver takes the
wheel back. It must report READY, engage, track, feed the watchdog, let go when the driver
takes over, and on SIGTERM send a last frame that is not enabled and exit 0.

The venv gets the package from the wheel alone; its dependencies come from this test's own
environment (a path file in the venv), so that the test needs no second download of numpy and
the solvers. Skips with the reason where network namespaces are missing (not root, no `ip`).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import sysconfig
import threading
from pathlib import Path

import pytest
from test_deploy import _environment, _exec_start_argv

from controller.law.path_file import write_csv
from hil.scenario import load_scenario

pytestmark = [pytest.mark.bus, pytest.mark.timeout(300)]
ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "driver_takeover_60kph"

#: in the namespace: every SteeringCommand until the stop file appears, then the last one's
#: enable bit and how many there were, as JSON
LISTENER = """
import json, os, sys, time
from dbc.bus import open_bus
from dbc.codec import Rejected, load_database
db = load_database()
stop = sys.argv[1]
bus = open_bus("udp_multicast")
enables = []
deadline = None
while deadline is None or time.monotonic() < deadline:
    msg = bus.recv(timeout=0.1)
    if msg is not None and msg.arbitration_id == db.spec("SteeringCommand").frame_id:
        decoded = db.decode(msg)
        if not isinstance(decoded, Rejected):
            enables.append(int(decoded[1]["SteerEnable"]))
    if deadline is None and os.path.exists(stop):
        deadline = time.monotonic() + 1.0
bus.shutdown()
print(json.dumps({"count": len(enables), "last_enable": enables[-1] if enables else None}))
"""


@pytest.fixture(scope="module")
def venv(tmp_path_factory) -> Path:
    """A fresh venv with the wheel of this checkout installed (module docstring)."""
    where = tmp_path_factory.mktemp("deploy")
    # built from a copy of the files git knows of: setuptools writes build/ and *.egg-info beside
    # the sources it builds, and a checkout's egg-info on PYTHONPATH reads as installed
    source = where / "source"
    tracked = subprocess.run(["git", "ls-files", "-z", "--cached", "--others",
                              "--exclude-standard"], cwd=ROOT, capture_output=True,
                             check=True).stdout.decode().split("\0")
    for name in (n for n in tracked if n and (ROOT / n).is_file()):
        (source / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, source / name)
    clean = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                            str(where / "dist"), str(source)], capture_output=True, text=True,
                           timeout=240, env=clean)
    # a wheel that does not build is a packaging failure, not a missing facility: the build
    # needs what `make test` needs already (the package index, for setuptools)
    assert built.returncode == 0, f"the wheel did not build: {built.stderr.strip()[-500:]}"
    wheel = next((where / "dist").glob("tubesteer-*.whl"))
    subprocess.run([sys.executable, "-m", "venv", str(where / "venv")], check=True,
                   timeout=120, env=clean)
    py = where / "venv" / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index",
                    str(wheel)], check=True, capture_output=True, timeout=120, env=clean)
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()"
                           "['purelib'])"], capture_output=True, text=True, check=True,
                          env=clean)
    (Path(site.stdout.strip()) / "test-dependencies.pth").write_text(
        sysconfig.get_paths()["purelib"] + "\n")
    return where / "venv"


def test_the_package_comes_from_the_wheel_and_the_in_car_program_needs_no_plotting(venv):
    probe = subprocess.run(
        [str(venv / "bin" / "python"), "-c",
         "import sys, controller, controller.__main__, controller.node.run, dbc.selfcheck\n"
         "print(controller.__file__); print('matplotlib' in sys.modules)"],
        capture_output=True, text=True, cwd=venv, env={"PATH": os.environ["PATH"]},
        timeout=60)
    where, plotting = probe.stdout.split()
    assert where.startswith(str(venv)), where
    assert plotting == "False"
    version = subprocess.run([str(venv / "bin" / "tubesteer-controller"), "--version"],
                             capture_output=True, text=True, timeout=60)
    assert version.returncode == 0 and "0.2.0" in version.stdout


def test_the_service_runs_engages_lets_the_driver_take_over_and_stops(venv, netns, tmp_path):
    path = tmp_path / "path.csv"
    write_csv(load_scenario(SCENARIO).path, path)
    config = tmp_path / "controller.toml"
    config.write_text('[mpc]\nprofile = "tubesteer"\n')
    env = _environment() | {"TUBESTEER_BUS": "udp_multicast", "TUBESTEER_PATH": str(path)}
    argv = [str(venv / "bin" / "tubesteer-controller") if w.endswith("/tubesteer-controller")
            else str(config) if w == "/etc/tubesteer/controller.toml" else w
            for w in _exec_start_argv(env)]

    notify = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(notify))
    sock.settimeout(0.1)
    messages: list[str] = []
    ready = threading.Event()
    done = threading.Event()

    def listen() -> None:  # as systemd does
        while not done.is_set():
            with contextlib.suppress(TimeoutError):
                messages.append(sock.recv(4096).decode())
                if messages[-1].startswith("READY=1"):
                    ready.set()

    listening = threading.Thread(target=listen, daemon=True)
    listening.start()
    stop_file = tmp_path / "stop"
    listener = netns.python(LISTENER, str(stop_file))
    node_env = {"PATH": os.environ["PATH"], "NOTIFY_SOCKET": str(notify),
                "WATCHDOG_USEC": "1000000", "OPENBLAS_NUM_THREADS": "1"}
    node = netns.popen(argv, env=node_env, cwd=tmp_path, stdout=subprocess.PIPE,
                       stderr=subprocess.PIPE, text=True)
    try:
        assert ready.wait(90), f"no READY=1: {messages}"
        out = tmp_path / "run"
        car = netns.popen([sys.executable, "-m", "hil", "run", "--scenario", SCENARIO,
                           "--bus", "udp_multicast", "--realtime", "--external-controller",
                           "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT),
                               "OPENBLAS_NUM_THREADS": "1"})
        _, car_err = car.communicate(timeout=120)
        assert car.returncode == 0, car_err
        node.send_signal(signal.SIGTERM)
        _, node_err = node.communicate(timeout=30)
    finally:
        node.kill()
        stop_file.touch()
        heard, _ = listener.communicate(timeout=30)
        done.set()
        listening.join()
        sock.close()
    assert node.returncode == 0, node_err
    assert json.loads(heard)["last_enable"] == 0  # the last frame on the bus: not enabled

    assert messages[0].startswith("READY=1")
    statuses = [m for m in messages if m.startswith("STATUS=")]
    assert "STATUS=ACTIVE" in statuses
    assert "STATUS=STANDBY" in statuses[statuses.index("STATUS=ACTIVE"):]  # the takeover
    assert messages.count("WATCHDOG=1") >= 5
    assert messages[-1] == "STOPPING=1"

    report = json.loads((out / "report.json").read_text())
    assert report["command_frames"] >= 400
    assert report["steering_limits_respected"]
    assert report["max_abs_e_y_m"] < 0.5  # engaged, it tracked
    torque = next(o for o in report["driver_overrides"] if o["action"] == "steer_torque")
    assert torque["released_after_s"] is not None and torque["released_after_s"] < 0.3
    rejected = dict(report["rejected_by_plant"])
    assert set(rejected) <= {"STEP_LIMIT"}, rejected
