"""The path file: a reference path as CSV text, read and written.

CSV format (read by :func:`load_csv`, written by :func:`write_csv`). UTF-8 text, one point per
line. Lines whose first non-blank character is ``#`` are comments and blank lines are ignored,
anywhere in the file. The first other line is the header, exactly ``x_m,y_m`` or
``x_m,y_m,speed_mps`` (spaces around names allowed). Every following line holds that many
comma-separated decimal numbers: x and y [m] in the local frame (within +-``MAX_COORDINATE_M``)
and, if present, the reference speed [m/s] (finite, >= 0). A file is refused with a ValueError
naming the line when: the header is wrong; a line has the wrong number of fields or a field is
not a finite number; a coordinate lies beyond +-``MAX_COORDINATE_M``; a point repeats
the previous point (a zero-length segment, shorter than ``DUPLICATE_TOLERANCE_M``); a speed is
negative; or the path has fewer than 3 points or is shorter than ``min_length_m``. Points that are
not consecutive may coincide (a closed loop, a crossing).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from controller.law.path import (
    MIN_PATH_LENGTH_M,
    ReferencePath,
    build_path,
)

_HEADER_XY = ("x_m", "y_m")
_HEADER_XYV = ("x_m", "y_m", "speed_mps")


def parse_csv(text: str, *, source: str = "<text>", min_length_m: float = MIN_PATH_LENGTH_M,
              curvature_half_window_m: float | None = None) -> ReferencePath:
    """Parse the CSV format of the module docstring; errors read ``source:line: reason``."""
    header: tuple[str, ...] | None = None
    rows: list[tuple[float, ...]] = []
    line_numbers: list[int] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        stripped = raw.strip()
        if not stripped or stripped.startswith("#"):
            continue
        names = tuple(part.strip() for part in stripped.split(","))
        if header is None:
            if names not in (_HEADER_XY, _HEADER_XYV):
                raise ValueError(f"{source}:{number}: header must be 'x_m,y_m' or "
                                 f"'x_m,y_m,speed_mps', got {stripped!r}")
            header = names
            continue
        if len(names) != len(header):
            raise ValueError(f"{source}:{number}: expected {len(header)} fields "
                             f"({','.join(header)}), got {len(names)}: {stripped!r}")
        values = []
        for name, part in zip(header, names, strict=True):
            try:
                value = float(part)
            except ValueError:
                raise ValueError(f"{source}:{number}: {name} is not a number: {part!r}") from None
            if not math.isfinite(value):
                raise ValueError(f"{source}:{number}: {name} is not finite: {part!r}")
            values.append(value)
        rows.append(tuple(values))
        line_numbers.append(number)
    if header is None:
        raise ValueError(f"{source}: no header line ('x_m,y_m' or 'x_m,y_m,speed_mps') found")
    data = np.array(rows, dtype=float).reshape(-1, len(header))
    speed = data[:, 2] if len(header) == 3 else None
    return build_path(data[:, 0], data[:, 1], speed, [f"{source}:{n}" for n in line_numbers],
                  curvature_half_window_m, min_length_m, source=source)


def load_csv(file: str | Path, *, min_length_m: float = MIN_PATH_LENGTH_M,
             curvature_half_window_m: float | None = None) -> ReferencePath:
    """Read a path file (format in the module docstring); ValueError names the bad line."""
    raw = Path(file).read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise ValueError(f"{file}:{line}: not UTF-8 text") from None
    return parse_csv(text, source=str(file), min_length_m=min_length_m,
                     curvature_half_window_m=curvature_half_window_m)


def format_csv(path: ReferencePath, comments: Iterable[str] = ()) -> str:
    """The CSV text of ``path`` (points and speed only); floats are written round-trip exact."""
    lines = [f"# {c}" for comment in comments for c in comment.splitlines() or [""]]
    if path.speed_mps is None:
        lines.append(",".join(_HEADER_XY))
        lines += [f"{x!r},{y!r}" for x, y in zip(path.x_m.tolist(), path.y_m.tolist(),
                                                 strict=True)]
    else:
        lines.append(",".join(_HEADER_XYV))
        lines += [f"{x!r},{y!r},{v!r}" for x, y, v in zip(
            path.x_m.tolist(), path.y_m.tolist(), path.speed_mps.tolist(), strict=True)]
    return "\n".join(lines) + "\n"


def write_csv(path: ReferencePath, file: str | Path, comments: Iterable[str] = ()) -> None:
    """Write ``path`` to ``file`` in the format :func:`load_csv` reads, with ``# comments``."""
    Path(file).write_text(format_csv(path, comments), encoding="utf-8")
