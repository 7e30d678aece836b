"""The nodes' logging: stdlib ``logging`` records to stderr, which systemd's journal takes.

Under systemd (``JOURNAL_STREAM`` set: stderr is the journal's stream) each line starts with its
syslog priority in angle brackets, the sd-daemon(3) convention journald reads, so
``journalctl -p warning`` finds the node's warnings; elsewhere lines carry the level's name.
"""

from __future__ import annotations

import logging
import os
import sys

#: syslog priorities of the logging levels (sd-daemon(3): <3> error ... <7> debug)
_PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6,
             logging.DEBUG: 7}


class _JournalFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        priority = _PRIORITY.get(record.levelno, 6)
        return f"<{priority}>{super().format(record)}"


def configure(level: int = logging.INFO) -> None:
    """Send the root logger's records at ``level`` and above to stderr (once per process)."""
    root = logging.getLogger()
    if any(getattr(h, "_tubesteer", False) for h in root.handlers):
        return
    handler = logging.StreamHandler(sys.stderr)
    handler._tubesteer = True  # type: ignore[attr-defined]
    if os.environ.get("JOURNAL_STREAM"):
        handler.setFormatter(_JournalFormatter("%(name)s: %(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root.addHandler(handler)
    root.setLevel(level)
