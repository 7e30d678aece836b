"""tools.vcan_vm (make test-vcan): which kernel it boots, what it runs inside, how it reads the
results; the VM itself is run by make test-vcan, not here."""

from __future__ import annotations

from pathlib import Path

from tools.vcan_vm import guest_command, main, newest_kernel, results, socketcan_tests

ROOT = Path(__file__).resolve().parents[1]


def test_the_newest_kernel_is_chosen_by_its_version_numbers(tmp_path: Path) -> None:
    assert newest_kernel(tmp_path) is None
    for name in ("vmlinuz-6.1.0-9-amd64", "vmlinuz-6.1.0-50-amd64", "vmlinuz-5.10.0-99-amd64"):
        (tmp_path / name).write_text("")
    assert newest_kernel(tmp_path) == tmp_path / "vmlinuz-6.1.0-50-amd64"


def test_the_guest_brings_vcan0_up_and_turns_a_skip_into_a_failure(tmp_path: Path) -> None:
    cmd = guest_command(tmp_path, Path("/p/python"), 900.0, ["tests/a.py::t"])
    assert cmd.index("modprobe vcan") < cmd.index("ip link set up vcan0") < cmd.index("pytest")
    assert "TUBESTEER_REQUIRE_VCAN=1" in cmd and "-o timeout=900" in cmd
    assert cmd.endswith("tests/a.py::t") and str(tmp_path / "junit.xml") in cmd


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
