"""The plant's parameter checks shared by its dataclasses."""

from __future__ import annotations

import math


def require_finite(obj: object, names: tuple[str, ...]) -> None:
    """Raise ValueError naming the first field of ``names`` on ``obj`` that is not a finite
    number (a bool is not a number here)."""
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool) or not isinstance(value, int | float) \
                or not math.isfinite(value):
            raise ValueError(f"{type(obj).__name__}.{name} must be a finite number, "
                             f"got {value!r}")
