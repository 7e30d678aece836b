"""The nodes' log lines: syslog priorities for the journal under systemd, level names elsewhere."""

from __future__ import annotations

import logging
import subprocess
import sys

import pytest

SCRIPT = ("import logging; from controller.node import log_setup; log_setup.configure(); "
          "logging.getLogger('tubesteer.test').warning('mode ACTIVE -> FAULT'); "
          "logging.getLogger('tubesteer.test').info('mode OFF -> STANDBY'); "
          "logging.getLogger('tubesteer.test').debug('not shown')")


@pytest.mark.parametrize(("journal", "expected"), [
    (True, ["<4>tubesteer.test: mode ACTIVE -> FAULT", "<6>tubesteer.test: mode OFF -> STANDBY"]),
    (False, ["WARNING tubesteer.test: mode ACTIVE -> FAULT",
             "INFO tubesteer.test: mode OFF -> STANDBY"]),
])
def test_log_lines_carry_their_priority_for_the_journal(journal: bool,
                                                        expected: list[str]) -> None:
    env = {"PATH": "/usr/bin:/bin"}
    if journal:
        env["JOURNAL_STREAM"] = "8:12345"
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                          text=True, timeout=60, check=True)
    assert proc.stderr.splitlines() == expected


def test_configure_twice_adds_one_handler() -> None:
    from controller.node import log_setup

    root = logging.getLogger()
    saved, level = list(root.handlers), root.level
    # a command line run earlier in this process may have configured it already
    for h in saved:
        if getattr(h, "_tubesteer", False):
            root.removeHandler(h)
    others = list(root.handlers)
    try:
        log_setup.configure()
        log_setup.configure()
        assert len(root.handlers) == len(others) + 1
    finally:
        for h in list(root.handlers):
            root.removeHandler(h)
        for h in saved:
            root.addHandler(h)
        root.setLevel(level)
