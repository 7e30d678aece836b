"""The ``--internals`` file: one JSON line per cycle, with a size cap.

At 50 cycles a second a record of about 2 kB is 360 MB an hour; a node in a car runs for days.
When the file reaches ``max_bytes`` it is renamed to ``NAME.1`` (replacing the one before) and a
new one is started, as logrotate's ``copytruncate``-free rotation would: at most twice the cap
on disk, and the newest lines always in ``NAME``.
"""

from __future__ import annotations

import os
from pathlib import Path


class InternalsLog:
    """Lines appended to ``path``, rotated to ``path.1`` once it holds ``max_bytes``."""

    def __init__(self, path: str | Path, max_bytes: int) -> None:
        if max_bytes <= 0:
            raise ValueError(f"max_bytes must be positive, got {max_bytes!r}")
        self.path = Path(path)
        self.max_bytes = max_bytes
        self.rotations = 0
        self._file = self.path.open("w")  # OSError: the caller names the argument
        self._size = 0

    def write_line(self, line: str) -> None:
        """Append ``line`` (without its newline)."""
        data = line + "\n"
        if self._size and self._size + len(data) > self.max_bytes:
            self._rotate()
        self._file.write(data)
        self._size += len(data)

    def close(self) -> None:
        self._file.close()

    def _rotate(self) -> None:
        self._file.close()
        os.replace(self.path, self.path.with_name(self.path.name + ".1"))
        self._file = self.path.open("w")
        self._size = 0
        self.rotations += 1
