"""Which software and which configuration this is: the installed package's version (for
``--version`` and the recordings) and the key of a configuration (for a design file)."""

from __future__ import annotations

import hashlib
import importlib.metadata
from dataclasses import replace

from controller.node.params import ControllerParams, dump_params


def package_version() -> str:
    """The installed tubesteer's version (``unknown (not installed)`` from a bare source tree)."""
    try:
        return importlib.metadata.version("tubesteer")
    except importlib.metadata.PackageNotFoundError:
        return "unknown (not installed)"


def design_key(setup: ControllerParams, version: str | None = None) -> str:
    """The key a design file carries: a hash of the whole configuration (as dump_params writes
    it) and the software version (default: this one's). Shadow mode is left out: it changes
    what the node does with the law's output, not the law, so one design serves both."""
    version = package_version() if version is None else version
    setup = replace(setup, node=replace(setup.node, shadow=False))
    text = f"tubesteer {version}\n{dump_params(setup)}"
    return hashlib.sha256(text.encode()).hexdigest()
