"""The ``--internals`` file: one JSON line per cycle, with a size cap.

At 50 cycles a second a record of about 2 kB is 360 MB an hour; a node in a car runs for days.
The file is written by the standard library's :class:`logging.handlers.RotatingFileHandler`:
when the next line would reach ``max_bytes`` the file is renamed to ``NAME.1`` (replacing the
one before) and a new one is started, so at most twice the cap is on disk and the newest lines
are always in ``NAME``.
"""

from __future__ import annotations

import logging
import logging.handlers
import os
from pathlib import Path


class InternalsLog:
    """Lines appended to ``path``, rotated to ``path.1`` once it holds ``max_bytes``."""

    def __init__(self, path: str | Path, max_bytes: int) -> None:
        if max_bytes <= 0:
            raise ValueError(f"max_bytes must be positive, got {max_bytes!r}")
        self.path = Path(path)
        # mode "w": a run's internals start empty (RotatingFileHandler appends by default)
        self.path.open("w").close()  # OSError: the caller names the argument
        self._handler = logging.handlers.RotatingFileHandler(
            self.path, maxBytes=max_bytes, backupCount=1, encoding="utf-8")
        self._handler.setFormatter(logging.Formatter("%(message)s"))
        self._handler.rotator = self._rotate
        self.rotations = 0

    def write_line(self, line: str) -> None:
        """Append ``line`` (without its newline)."""
        self._handler.handle(logging.makeLogRecord({"msg": line, "levelno": logging.INFO}))

    def close(self) -> None:
        self._handler.close()

    def _rotate(self, source: str, dest: str) -> None:
        """The handler's rename of ``NAME`` to ``NAME.1``, counted."""
        os.replace(source, dest)
        self.rotations += 1
