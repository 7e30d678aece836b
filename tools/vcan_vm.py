"""The SocketCAN tests in a throwaway virtual machine whose kernel has vcan: ``make test-vcan``.

    python -m tools.vcan_vm [--kernel /boot/vmlinuz-VERSION] [--timeout-s 900]

This machine's kernel (and CI's) has no CAN; Debian's kernel has ``vcan``, ``can`` and
``can-raw`` as modules. virtme-ng boots that kernel under QEMU over a read-only view of this
system (so the project's ``.venv`` works inside), pure emulation (a KVM guest hangs at boot
here). Inside, ``vcan0`` is brought up and the tests marked ``socketcan`` run with
TUBESTEER_REQUIRE_VCAN=1, so a test that cannot reach vcan0 fails instead of skipping. Python
runs 10-30x slower under emulation: each test's timeout is scaled to ``--timeout-s``.

Needs root. What is missing is installed first: Debian's ``qemu-system-x86``,
``linux-image-amd64``, ``busybox-static`` and ``can-utils`` (apt-get), and virtme-ng (the
project's ``vcan`` extra, pip). Prints one line per test and exits 1 if any test failed or
skipped, or none ran; 2 for what it cannot do (not root, no kernel, the VM did not start).
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
APT_PACKAGES = {"qemu-system-x86_64": "qemu-system-x86", "busybox": "busybox-static",
                "candump": "can-utils"}
KERNEL_PACKAGE = "linux-image-amd64"
#: the longest timeout marker of a test module (tests/test_bus.py), native seconds
LONGEST_MARKER_TIMEOUT_S = 30.0


_KERNEL = re.compile(r"vmlinuz-(\d+(?:\.\d+)*)-(\d+)-amd64")


def _version_key(path: Path) -> tuple[int, ...]:
    """Sort key of /boot/vmlinuz-6.1.0-50-amd64: its version and ABI numbers."""
    m = _KERNEL.fullmatch(path.name)
    assert m is not None
    return (*(int(n) for n in m.group(1).split(".")), int(m.group(2)))


def newest_kernel(boot: Path = Path("/boot")) -> Path | None:
    """The newest /boot/vmlinuz-VERSION-ABI-amd64: Debian's generic kernel, which builds vcan
    as a module (not a -cloud- or -rt- flavour)."""
    kernels = sorted((p for p in boot.glob("vmlinuz-*") if _KERNEL.fullmatch(p.name)),
                     key=_version_key)
    return kernels[-1] if kernels else None


def missing_packages(boot: Path = Path("/boot")) -> list[str]:
    """The Debian packages this needs and the system lacks."""
    missing = [pkg for cmd, pkg in APT_PACKAGES.items() if shutil.which(cmd) is None]
    if newest_kernel(boot) is None:
        missing.append(KERNEL_PACKAGE)
    return missing


def _install(missing: list[str], python: Path) -> None:
    if missing:
        print(f"installing {' '.join(missing)} (apt-get)", file=sys.stderr)
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        subprocess.run(["apt-get", "update", "-q"], check=True, env=env,
                       stdout=subprocess.DEVNULL)
        subprocess.run(["apt-get", "install", "-y", "-q", *missing], check=True, env=env,
                       stdout=subprocess.DEVNULL)
    if not (python.parent / "vng").exists():
        print("installing virtme-ng (pip, the vcan extra)", file=sys.stderr)
        subprocess.run([str(python), "-m", "pip", "install", "-q", "virtme-ng>=1.30"],
                       check=True)


class CollectionError(RuntimeError):
    """The tests marked socketcan could not be collected here."""


def socketcan_tests(python: Path) -> list[str]:
    """The ids of the tests marked ``socketcan``, collected here (natively: collecting every
    test module under emulation would take minutes), so that the VM imports only their files.
    Raises :class:`CollectionError` if the collection fails (a module that does not import
    would otherwise hide its tests)."""
    found = subprocess.run([str(python), "-m", "pytest", "-m", "socketcan", "--collect-only",
                            "-q", "-p", "no:cacheprovider"], cwd=ROOT, capture_output=True,
                           text=True, timeout=300)
    if found.returncode != 0:
        tail = "\n".join((found.stdout + found.stderr).strip().splitlines()[-5:])
        raise CollectionError(f"pytest --collect-only -m socketcan exited {found.returncode}: "
                              f"{tail}")
    # the ids, one a line, up to the blank line before pytest's summary
    ids = []
    for line in found.stdout.splitlines():
        if not line.strip():
            break
        ids.append(line)
    return ids


def guest_command(rw: Path, python: Path, timeout_s: float, tests: list[str]) -> str:
    """What runs inside the VM (a shell command line): vcan0 up, then ``tests``, their results
    to ``rw``; every timeout of the tests scaled for emulation (conftest.py)."""
    # a test's own timeout marker wins over -o timeout; the longest the suite sets is 30 s
    # (test_bus.py), sized for a native run: scaled so that it too becomes timeout_s
    scale = max(1.0, timeout_s / LONGEST_MARKER_TIMEOUT_S)
    pytest = ["env", "PYTHONDONTWRITEBYTECODE=1", "OPENBLAS_NUM_THREADS=1",
              "TUBESTEER_REQUIRE_VCAN=1", f"TUBESTEER_TIMEOUT_SCALE={scale:g}", str(python),
              "-m", "pytest", "-p", "no:cacheprovider", "-q", f"--basetemp={rw / 'pytest'}",
              f"--junitxml={rw / 'junit.xml'}", "-o", f"timeout={int(timeout_s)}", *tests]
    return ("modprobe vcan && ip link add dev vcan0 type vcan && ip link set up vcan0 && "
            + shlex.join(pytest))


def results(junit: Path) -> list[tuple[str, str, float, str]]:
    """(test id, outcome, seconds, message) of each test case in a JUnit XML file."""
    out = []
    for case in ET.parse(junit).getroot().iter("testcase"):
        name = f"{case.get('classname', '')}::{case.get('name', '')}"
        outcome, message = "passed", ""
        for tag in ("failure", "error", "skipped"):
            child = case.find(tag)
            if child is not None:
                outcome = {"failure": "failed", "error": "error", "skipped": "skipped"}[tag]
                message = (child.get("message") or "").splitlines()[0][:160] if (
                    child.get("message")) else ""
                break
        out.append((name, outcome, float(case.get("time", 0.0)), message))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.vcan_vm",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--kernel", type=Path, default=None,
                        help="the kernel to boot (default: the newest /boot/vmlinuz-*)")
    parser.add_argument("--timeout-s", type=float, default=900.0,
                        help="each test's timeout inside the VM (default: 900 s)")
    args = parser.parse_args(argv)
    if not args.timeout_s > 0:
        print(f"error: --timeout-s {args.timeout_s}: want a positive number of seconds",
              file=sys.stderr)
        return 2
    if os.geteuid() != 0:
        print("error: make test-vcan needs root (apt-get, and the VM's root user)",
              file=sys.stderr)
        return 2
    python = ROOT / ".venv" / "bin" / "python"
    if not python.exists():
        print(f"error: {python} is missing (make .venv/.installed)", file=sys.stderr)
        return 2
    try:
        _install(missing_packages(), python)
    except (subprocess.CalledProcessError, OSError) as exc:
        print(f"error: cannot install what the VM needs: {exc}", file=sys.stderr)
        return 2
    kernel = args.kernel or newest_kernel()
    if kernel is None:
        print(f"error: no Debian kernel in /boot (apt-get install {KERNEL_PACKAGE})",
              file=sys.stderr)
        return 2
    if not kernel.exists():
        print(f"error: --kernel {kernel}: no such file", file=sys.stderr)
        return 2
    try:
        tests = socketcan_tests(python)
    except (CollectionError, subprocess.TimeoutExpired) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not tests:
        print("error: no test is marked socketcan", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="tubesteer-vcan-") as tmp:
        rw = Path(tmp)
        env = {**os.environ, "PATH": f"{python.parent}:{os.environ.get('PATH', '')}"}
        cmd = [str(python.parent / "vng"), "--run", str(kernel), "--disable-kvm", "--force-9p",
               "--cpus", "2", "--memory", "2G", "--user", "root", "--cwd", str(ROOT),
               "--rwdir", str(rw), "--exec", guest_command(rw, python, args.timeout_s, tests)]
        t0 = time.monotonic()
        print(f"booting {kernel.name} under QEMU (emulated) with vcan0", file=sys.stderr)
        # a session of its own: virtme forks QEMU, and a timeout must take both down
        vm_proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE,
                                   stderr=subprocess.STDOUT, text=True, start_new_session=True)
        try:
            output, _ = vm_proc.communicate(timeout=args.timeout_s * (len(tests) + 1) + 120)
        except subprocess.TimeoutExpired:
            os.killpg(vm_proc.pid, signal.SIGKILL)
            vm_proc.wait()
            print("error: the VM did not finish in time (stopped)", file=sys.stderr)
            return 2
        junit = rw / "junit.xml"
        if not junit.exists():
            tail = "\n".join(output.strip().splitlines()[-20:])
            print(f"error: the VM ran no tests (exit {vm_proc.returncode}):\n{tail}",
                  file=sys.stderr)
            return 2
        try:
            rows = results(junit)
        except ET.ParseError as exc:
            print(f"error: the VM's test report is not JUnit XML: {exc}", file=sys.stderr)
            return 2
    for name, outcome, seconds, message in rows:
        print(f"{outcome.upper():8s} {name} ({seconds:.1f} s){': ' + message if message else ''}")
    bad = [r for r in rows if r[1] != "passed"]
    if len(rows) != len(tests):
        print(f"FAILED   {len(tests)} tests were asked for and {len(rows)} reported")
    print(f"{len(rows) - len(bad)} of {len(tests)} SocketCAN tests passed in the VM "
          f"({time.monotonic() - t0:.0f} s with the boot)")
    return 1 if bad or len(rows) != len(tests) else 0


if __name__ == "__main__":
    sys.exit(main())
