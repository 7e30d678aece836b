"""The offline design of a controller in a file: built once (``python -m controller prepare``),
loaded at start-up (``controller run --design``), so that a node is ready in about the time of
its imports.

The file is a NumPy ``.npz`` archive (no pickle: it loads with ``allow_pickle=False``): the
arrays of the designs laid end to end in one entry per dtype (an entry of each array took
0.14 ms to find and read apiece: 2,281 of them, 0.5 s, for the tubesteer profile's 95 speed
points), and one JSON entry ``meta`` that holds the rest and where each array lies,
each frozen dataclass as its class's name (only classes of ``controller.law``) and its fields,
so loading rebuilds the same objects through their constructors and their checks. ``meta``
also holds the key of what the design was built from (a hash of the configuration and the
software version): a file built from another configuration is refused, never used.
"""

from __future__ import annotations

import dataclasses
import enum
import importlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

#: the file layout's version: a file of another one is refused
FORMAT = 5
_ALLOWED_PREFIX = "controller.law."


class DesignCacheError(ValueError):
    """A design file that cannot be used: unreadable, of another format, or of another
    configuration; the message says which and what to do."""


def save_designs(path: str | Path, designs: dict[float, Any], key: str) -> None:
    """Write ``designs`` (speed [m/s] -> design dataclass) with the configuration's ``key``."""
    arrays = _Packed()
    encoded = {repr(float(v)): _encode(d, arrays) for v, d in designs.items()}
    meta = json.dumps({"format": FORMAT, "key": key, "designs": encoded})
    with Path(path).open("wb") as f:
        np.savez_compressed(f, meta=np.array(meta), **arrays.entries())


def load_designs(path: str | Path, key: str) -> dict[float, Any]:
    """The designs of ``path``, if it was built for ``key``; else a DesignCacheError."""
    try:
        with np.load(Path(path), allow_pickle=False) as archive:
            meta = json.loads(str(archive["meta"]))
            if meta.get("format") != FORMAT:
                raise DesignCacheError(f"{path}: design file format {meta.get('format')!r}, "
                                       f"this software reads {FORMAT}: build it again "
                                       "(python -m controller prepare)")
            if meta.get("key") != key:
                raise DesignCacheError(f"{path}: built for another configuration or software "
                                       "version than this one: build it again with the same "
                                       "--config (python -m controller prepare)")
            arrays = {name.removeprefix("dtype_"): archive[name] for name in archive.files
                      if name.startswith("dtype_")}
    except DesignCacheError:
        raise
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        raise DesignCacheError(f"{path}: not a design file ({exc})") from None
    try:
        return {float(v): _decode(d, arrays) for v, d in meta["designs"].items()}
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise DesignCacheError(f"{path}: a design in it cannot be rebuilt ({exc})") from None


def _name(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def _class(name: str) -> type:
    module, _, qualname = name.partition(":")
    if not module.startswith(_ALLOWED_PREFIX):
        raise ValueError(f"class {name!r} is not one of controller.law's")
    return getattr(importlib.import_module(module), qualname)


class _Packed:
    """The arrays of a design file as they are saved: laid end to end, one run per dtype."""

    def __init__(self) -> None:
        self._parts: dict[str, list[np.ndarray]] = {}
        self._sizes: dict[str, int] = {}

    def add(self, array: np.ndarray) -> list:
        """Append ``array``; where it lies: [dtype, offset, shape]."""
        dtype = array.dtype.str
        offset = self._sizes.get(dtype, 0)
        self._parts.setdefault(dtype, []).append(array.ravel())
        self._sizes[dtype] = offset + array.size
        return [dtype, offset, list(array.shape)]

    def entries(self) -> dict[str, np.ndarray]:
        return {f"dtype_{dtype}": np.concatenate(parts) for dtype, parts in self._parts.items()}


def _encode(value: Any, arrays: _Packed) -> Any:
    if isinstance(value, np.ndarray):
        return {"__array__": arrays.add(value)}
    if isinstance(value, enum.Enum):
        return {"__enum__": _name(type(value)), "value": value.value}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = {f.name: _encode(getattr(value, f.name), arrays)
                  for f in dataclasses.fields(value) if f.init}
        return {"__dataclass__": _name(type(value)), "fields": fields}
    if isinstance(value, tuple):
        return {"__tuple__": [_encode(v, arrays) for v in value]}
    if isinstance(value, list):
        return [_encode(v, arrays) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise TypeError(f"a design holds a {type(value).__name__}, which a design file cannot")


def _decode(value: Any, arrays: dict[str, np.ndarray]) -> Any:
    if isinstance(value, dict):
        if "__array__" in value:
            dtype, offset, shape = value["__array__"]
            size = math.prod(shape)
            flat = arrays[dtype]
            if not (isinstance(offset, int) and offset >= 0 and offset + size <= flat.size):
                raise ValueError(f"an array of {size} {dtype} at {offset!r} lies outside the "
                                 f"file's {flat.size}")
            # a copy of its own, as each array was when it was saved
            return flat[offset:offset + size].reshape(shape).copy()
        if "__enum__" in value:
            return _class(value["__enum__"])(value["value"])
        if "__tuple__" in value:
            return tuple(_decode(v, arrays) for v in value["__tuple__"])
        cls = _class(value["__dataclass__"])
        return cls(**{k: _decode(v, arrays) for k, v in value["fields"].items()})
    if isinstance(value, list):
        return [_decode(v, arrays) for v in value]
    return value
