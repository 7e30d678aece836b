"""deploy/: the systemd unit and its environment file say what the README says, and the node
accepts the command line they start it with."""

from __future__ import annotations

import configparser
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from controller.__main__ import build_parser

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
UNIT = DEPLOY / "tubesteer-controller.service"
ENV = DEPLOY / "controller.env"


def _unit() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # systemd's keys are case-sensitive
    parser.read(UNIT)
    return parser


def _environment() -> dict[str, str]:
    env = {}
    for line in ENV.read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            key, _, value = line.partition("=")
            env[key.strip()] = value.strip()
    return env


def _exec_start_argv(env: dict[str, str]) -> list[str]:
    """ExecStart as systemd expands it: ${VAR} is one word, $VAR splits at white space."""
    words = []
    for word in shlex.split(_unit()["Service"]["ExecStart"]):
        if word.startswith("${") and word.endswith("}"):
            words.append(env[word[2:-1]])
        elif word.startswith("$"):
            words.extend(env[word[1:]].split())
        else:
            words.append(word)
    return words


def test_the_unit_is_a_notify_service_with_a_watchdog_and_a_restart_policy() -> None:
    service = _unit()["Service"]
    assert service["Type"] == "notify"
    assert service["WatchdogSec"]
    assert service["Restart"] == "on-failure"
    assert service["KillSignal"] == "SIGTERM"
    assert service["CPUAffinity"] and service["LimitMEMLOCK"]
    assert service["EnvironmentFile"] == "/etc/tubesteer/controller.env"


def test_the_node_accepts_the_command_line_the_unit_starts_it_with() -> None:
    argv = _exec_start_argv(_environment())
    assert Path(argv[0]).name == "tubesteer-controller"
    args = build_parser().parse_args(argv[1:])
    assert args.bus == "socketcan:can0"
    assert str(args.config) == "/etc/tubesteer/controller.toml"
    # the extra options the environment file suggests parse too
    extra = _environment() | {"TUBESTEER_ARGS": "--internals /var/lib/tubesteer/i.jsonl"}
    assert build_parser().parse_args(_exec_start_argv(extra)[1:]).internals is not None


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze here")
def test_systemd_accepts_the_unit(tmp_path) -> None:
    """``systemd-analyze verify`` of the unit with ExecStart pointed at this venv's script."""
    script = Path(sys.executable).parent / "tubesteer-controller"
    if not script.exists():
        pytest.skip(f"{script} is not installed (pip install -e .)")
    text = UNIT.read_text().replace("/opt/tubesteer/venv/bin/tubesteer-controller", str(script))
    unit = tmp_path / UNIT.name
    unit.write_text(text)
    result = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "tubesteer-controller.service" not in result.stderr, result.stderr
