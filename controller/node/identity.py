"""Which software and which configuration this is: the installed package's version (for
``--version`` and the recordings), the key of a configuration (for a design file), and what the
ControllerInfo frame says on the bus once a second (:func:`controller_info`)."""

from __future__ import annotations

import hashlib
import importlib.metadata
import re
from dataclasses import replace
from pathlib import Path

from controller.node.authentication import SecOcParams
from controller.node.params import ControllerParams, dump_params
from dbc.codec import default_dbc_path


def package_version() -> str:
    """The installed tubesteer's version (``unknown (not installed)`` from a bare source tree)."""
    try:
        return importlib.metadata.version("tubesteer")
    except importlib.metadata.PackageNotFoundError:
        return "unknown (not installed)"


def design_key(setup: ControllerParams, version: str | None = None) -> str:
    """The key a design file carries: a hash of the whole configuration (as dump_params writes
    it) and the software version (default: this one's). Shadow mode and the key files are left
    out: they change what the node does with the law's output and how its frames are signed,
    not the law, so one design serves all of them."""
    version = package_version() if version is None else version
    text = f"tubesteer {version}\n{_configuration_text(setup)}"
    return hashlib.sha256(text.encode()).hexdigest()


def _configuration_text(setup: ControllerParams) -> str:
    """The configuration as a parameter file writes it, shadow mode and the key files (where
    a computer keeps them) left out."""
    return dump_params(replace(setup, node=replace(setup.node, shadow=False),
                               secoc=SecOcParams()))


def config_hash(setup: ControllerParams) -> str:
    """The SHA-256 of the effective configuration (hex; shadow mode and the key files left
    out)."""
    return hashlib.sha256(_configuration_text(setup).encode()).hexdigest()


def dbc_hash(path: str | Path | None = None) -> str:
    """The SHA-256 of the DBC file (hex; default: the packaged one)."""
    return hashlib.sha256(Path(path or default_dbc_path()).read_bytes()).hexdigest()


def version_numbers(version: str) -> tuple[int, int, int]:
    """MAJOR, MINOR, PATCH of a version string, each clamped to ControllerInfo's field (4, 6
    and 6 bits); (0, 0, 0) when it does not start with three numbers."""
    match = re.match(r"(\d+)\.(\d+)\.(\d+)", version)
    if match is None:
        return (0, 0, 0)
    major, minor, patch = (int(g) for g in match.groups())
    return (min(major, 15), min(minor, 63), min(patch, 63))


def controller_info(setup: ControllerParams, dbc_path: str | Path | None = None,
                    version: str | None = None) -> dict[str, int]:
    """The ControllerInfo frame's values: the profile, shadow mode, the first 16 bits of the
    DBC's and of the configuration's hash, and the software version."""
    major, minor, patch = version_numbers(package_version() if version is None else version)
    return {"Profile": int(setup.profile == "tubesteer"), "Shadow": int(setup.node.shadow),
            "DbcHash": int(dbc_hash(dbc_path)[:4], 16),
            "ConfigHash": int(config_hash(setup)[:4], 16),
            "SwVersionMajor": major, "SwVersionMinor": minor, "SwVersionPatch": patch}
