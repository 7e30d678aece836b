"""Checks of a configuration dataclass's fields in its ``__post_init__``, each error naming the
class and the field (``TyreSaturationConfig.friction_min``), as the parameter files report them."""

from __future__ import annotations

import math
from collections.abc import Iterable


def check_flags(obj: object, names: Iterable[str]) -> None:
    """Each field of ``names`` is a bool (not 0 or 1: a config file's mistake)."""
    for name in names:
        value = getattr(obj, name)
        if not isinstance(value, bool):
            raise ValueError(f"{type(obj).__name__}.{name} must be a bool, got {value!r}")


def check_positive(obj: object, names: Iterable[str], may_be_zero: Iterable[str] = ()) -> None:
    """Each field of ``names`` is a finite number > 0 (>= 0 for those of ``may_be_zero``)."""
    zero_ok = set(may_be_zero)
    for name in names:
        value = getattr(obj, name)
        if (isinstance(value, bool) or not isinstance(value, int | float)
                or not math.isfinite(value) or value < 0.0
                or (value == 0.0 and name not in zero_ok)):
            least = ">= 0" if name in zero_ok else "> 0"
            raise ValueError(f"{type(obj).__name__}.{name} must be a finite number {least}, "
                             f"got {value!r}")


def check_int(obj: object, names: Iterable[str], least: int) -> None:
    """Each field of ``names`` is an int (not a bool, not a float) >= ``least``."""
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise ValueError(f"{type(obj).__name__}.{name} must be an int >= {least}, "
                             f"got {value!r}")
