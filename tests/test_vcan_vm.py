"""tools.vcan_vm (make test-vcan): which kernel it boots, what it runs inside, how it reads the
results; the VM itself is run by make test-vcan, not here."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from tools.vcan_vm import (
    CollectionError,
    guest_command,
    main,
    newest_kernel,
    results,
    socketcan_tests,
)

ROOT = Path(__file__).resolve().parents[1]


def test_the_newest_kernel_is_chosen_by_its_version_numbers(tmp_path: Path) -> None:
    assert newest_kernel(tmp_path) is None
    for name in ("vmlinuz-6.1.0-9-amd64", "vmlinuz-6.1.0-50-amd64", "vmlinuz-5.10.0-99-amd64",
                 "vmlinuz-6.1.0-50-cloud-amd64", "vmlinuz-6.1.0-51-rt-amd64"):
        (tmp_path / name).write_text("")
    assert newest_kernel(tmp_path) == tmp_path / "vmlinuz-6.1.0-50-amd64"


def test_the_guest_brings_vcan0_up_and_turns_a_skip_into_a_failure(tmp_path: Path) -> None:
    cmd = guest_command(tmp_path / "a dir", Path("/p/python"), 900.0,
                        ["tests/a.py::t", "tests/a.py::u[x y;z]"])
    assert cmd.index("modprobe vcan") < cmd.index("ip link set up vcan0") < cmd.index("pytest")
    words = shlex.split(cmd.split(" && ")[-1])
    assert "TUBESTEER_REQUIRE_VCAN=1" in words and "TUBESTEER_TIMEOUT_SCALE=30" in words
    assert words[-2:] == ["tests/a.py::t", "tests/a.py::u[x y;z]"]  # quoted, one word each
    assert f"--junitxml={tmp_path / 'a dir' / 'junit.xml'}" in words
    assert words[words.index("-o") + 1] == "timeout=900"


def test_a_collection_that_fails_is_an_error_not_fewer_tests(tmp_path: Path) -> None:
    fake = tmp_path / "python"
    fake.write_text("#!/bin/sh\necho 'tests/a.py::t'\necho 'ERROR tests/b.py'\nexit 2\n")
    fake.chmod(0o755)
    with pytest.raises(CollectionError, match="exited 2"):
        socketcan_tests(fake)


def test_timeout_markers_are_scaled_for_emulation(tmp_path: Path) -> None:
    """A module's own timeout marker (test_bus.py has 30 s) wins over the command line's:
    TUBESTEER_TIMEOUT_SCALE scales it."""
    (tmp_path / "test_t.py").write_text(
        "import time, pytest\npytestmark = pytest.mark.timeout(0.5)\n"
        "def test_slow():\n    time.sleep(1.0)\n")
    (tmp_path / "conftest.py").write_text((ROOT / "tests" / "conftest.py").read_text())
    for scale, code in (("", 1), ("4", 0)):
        r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                            str(tmp_path / "test_t.py")], cwd=tmp_path, capture_output=True,
                           text=True, timeout=120,
                           env={**os.environ, "TUBESTEER_TIMEOUT_SCALE": scale})
        assert r.returncode == code, r.stdout


def test_every_socketcan_test_is_collected() -> None:
    ids = socketcan_tests(ROOT / ".venv" / "bin" / "python")
    assert "tests/test_bus.py::test_socketcan_vcan0_round_trips_frames" in ids
    assert "tests/test_lockstep_bus.py::test_a_lockstep_run_through_vcan0_is_what_candump_saw" \
        in ids
    assert all("socketcan" in i or "vcan0" in i for i in ids)


def test_a_skipped_or_failed_test_in_the_vm_is_read_as_such(tmp_path: Path) -> None:
    junit = tmp_path / "junit.xml"
    junit.write_text(
        '<testsuites><testsuite name="pytest">'
        '<testcase classname="tests.a" name="ok" time="1.5"/>'
        '<testcase classname="tests.a" name="gone" time="0.1">'
        '<skipped message="no vcan0 interface"/></testcase>'
        '<testcase classname="tests.b" name="bad" time="2.0">'
        '<failure message="assert 1 == 2&#10;more">trace</failure></testcase>'
        '</testsuite></testsuites>')
    assert results(junit) == [("tests.a::ok", "passed", 1.5, ""),
                              ("tests.a::gone", "skipped", 0.1, "no vcan0 interface"),
                              ("tests.b::bad", "failed", 2.0, "assert 1 == 2")]


def test_a_bad_timeout_is_refused_with_one_line(capsys) -> None:
    assert main(["--timeout-s", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--timeout-s" in err
